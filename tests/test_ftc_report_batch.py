"""`qfc report fac` on the batch engine: a batch flight of one vehicle is the in-process flight, record for record."""

from __future__ import annotations

import numpy as np

from qfc.studies.flights import FlightSpec, fly, fly_batched, fly_many_batched


def test_a_batch_of_one_is_the_in_process_flight_bit_for_bit():
    spec = FlightSpec("fac_sweep", 3, companion="default", duration=6.2,
                      plant_overrides={"faults": [{"rotor": 2, "loe": 0.5, "at": 5.6}]})
    single, (batched,) = fly(spec), fly_batched([spec])
    assert single.loe[:, 1].max() > 0.3  # the fault was accommodated: the supervisor's path is compared too
    for name in ("t", "mode", "failed_rotor", "loe", "thrust", "identified", "fast_loe", "disturbance", "reference"):
        np.testing.assert_array_equal(getattr(batched, name), getattr(single, name), err_msg=name)
    for key in ("x", "y", "z", "phi", "theta", "psi"):
        np.testing.assert_array_equal(batched.truth[key], single.truth[key], err_msg=key)
    for key in single.errors:
        np.testing.assert_allclose(batched.errors[key], single.errors[key], rtol=0, atol=1e-12, err_msg=key)
    assert batched.events == single.events


def test_batched_flights_come_back_in_the_order_asked_per_vehicle():
    specs = [FlightSpec("fac_sweep", seed, companion="default", duration=1.0, label=f"s{seed}",
                        plant_overrides={"faults": [{"rotor": rotor, "loe": 0.2, "at": 0.5}]})
             for rotor in (1, 2) for seed in (1, 2)]
    flown = fly_many_batched(specs, progress=False)
    assert [r.spec for r in flown] == specs
    assert not np.array_equal(flown[0].truth["x"], flown[1].truth["x"])  # each vehicle its own seed
    np.testing.assert_array_equal(flown[0].truth["gamma1"][-1], 0.2)
    np.testing.assert_array_equal(flown[2].truth["gamma2"][-1], 0.2)


def test_report_fac_flies_the_companions_asked_beside_the_baseline(capsys):
    from qfc.cli import main

    assert main(["report", "fac", "--seeds", "1", "--duration", "6", "--companions", "sequential", "baseline",
                 "--no-plots"]) == 0
    rows = [line.split()[0] for line in capsys.readouterr().out.splitlines()
            if line.split() and line.split()[0] in ("baseline", "fac", "default", "sequential")
            and len(line.split()) >= 10]
    assert rows == ["baseline", "sequential"]  # the baseline once, first; no default companion list


def test_report_ftc_flies_each_case_with_each_companion_asked(capsys):
    from qfc.cli import main

    assert main(["report", "ftc", "--cases", "3", "--rotors", "2", "--profiles", "ideal", "--duration", "1",
                 "--companions", "default", "sequential", "--no-plots"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("case 3 rotor 2 ideal")]
    assert [row.split("[")[1].split("]")[0] for row in rows] == ["default", "sequential"]
