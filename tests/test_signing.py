"""MAVLink 2 signing (qfc/wire/signing.py): the key file of `qfc keygen`, our own verification of incoming
frames (unsigned, wrongly signed and replayed frames refused by reason, a refused frame changes nothing), the
endpoints, and the processes: a signed flight that no unsigned or wrongly signed datagram reaches, `qfc inject`
and `qfc land` with and without the key, a ground station that signs as MAVProxy's `signing key` does."""

from __future__ import annotations

import hashlib
import os
import stat
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from qfc.cli import main as qfc_main  # noqa: E402
from qfc.ground.gcs import GcsView  # noqa: E402
from qfc.procs import Child  # noqa: E402
from qfc.sim import simulate  # noqa: E402
from qfc.wire import mavlink as wire  # noqa: E402
from qfc.wire import signing  # noqa: E402
from qfc.wire.mavlink import mavlink2  # noqa: E402
from sitl.truthlog import read_truth  # noqa: E402
from tests.support import LOOPBACK, counters, last_line, run_qfc  # noqa: E402

SECRET = hashlib.sha256(b"a test secret").digest()
OTHER = hashlib.sha256(b"someone else's").digest()


def packer(secret: bytes | None, sysid: int = 1, compid: int = 1, link_id: int = 0,
           timestamp: int | None = None) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if secret is not None:
        signing.sign_outgoing(mav, secret, link_id)
        if timestamp is not None:
            mav.signing.timestamp = timestamp
    return mav


def heartbeat() -> mavlink2.MAVLink_message:
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def keyfile(tmp_path, name: str = "mavlink.key"):
    path = tmp_path / name
    assert qfc_main(["keygen", str(path)]) == 0
    return path


# ------------------------------------------------------------------ key files
def test_keygen_writes_64_hex_characters_mode_0600_and_refuses_to_overwrite(tmp_path, capsys):
    path = keyfile(tmp_path)
    text = path.read_text()
    assert len(text.strip()) == 64 and int(text, 16) >= 0 and text.endswith("\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert signing.read_key(path) == hashlib.sha256(text.strip().encode()).digest()  # MAVProxy's passphrase rule
    capsys.readouterr()
    assert qfc_main(["keygen", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--force" in err and str(path) in err
    assert path.read_text() == text  # untouched
    path.chmod(0o644)
    assert qfc_main(["keygen", str(path), "--force"]) == 0
    assert path.read_text() != text and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert keyfile(tmp_path, "other.key").read_text() != path.read_text()  # random, not derived


@pytest.mark.parametrize("content, mode, why", [
    ("abc\n", 0o600, "64 hex"),
    ("z" * 64, 0o600, "64 hex"),
    ("ab" * 32, 0o644, "chmod 600"),
])
def test_a_bad_key_file_is_one_line_naming_the_option(tmp_path, capsys, monkeypatch, content, mode, why):
    path = tmp_path / "bad.key"
    path.write_text(content)
    path.chmod(mode)
    with pytest.raises(signing.KeyFileError, match=why):
        signing.read_key(path)
    for argv, option in ((["sitl", "--key", str(path), "--port", "0", "--log", str(tmp_path / "t.csv")], "--key"),
                         (["inject", "clear", "--plant", "127.0.0.1:9", "--timeout", "0.1"], "QFC_KEY")):
        monkeypatch.setenv("QFC_KEY", str(path))
        assert qfc_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and option in err and why in err, err


# ------------------------------------------------------------------ verification
def test_signed_frames_are_accepted_once_and_refused_by_reason():
    verifier = signing.SignatureVerifier(SECRET)
    good = heartbeat().pack(packer(SECRET))
    assert verifier.refusal(good) is None
    assert verifier.refusal(good) == "replayed"  # the same frame again
    assert verifier.refusal(heartbeat().pack(packer(None))) == "unsigned"
    assert verifier.refusal(heartbeat().pack(packer(OTHER))) == "bad_signature"
    tampered = bytearray(heartbeat().pack(packer(SECRET, link_id=3)))
    tampered[-1] ^= 0x01
    assert verifier.refusal(bytes(tampered)) == "bad_signature"
    now = signing.signing_timestamp()
    old = heartbeat().pack(packer(SECRET, sysid=7, timestamp=now - 120 * signing.UNITS_PER_SECOND))
    assert verifier.refusal(old) == "replayed"  # a new stream two minutes in the past
    recent = heartbeat().pack(packer(SECRET, sysid=8, timestamp=now - 30 * signing.UNITS_PER_SECOND))
    assert verifier.refusal(recent) is None
    # Streams are (link id, system, component): another link id of the same sender is its own stream.
    assert verifier.refusal(heartbeat().pack(packer(SECRET, link_id=9))) is None


def test_a_forged_frame_with_a_huge_timestamp_does_not_lock_the_sender_out():
    """pymavlink's check_signature stores a stream's timestamp before it checks the signature: one forged
    frame stamped far ahead would make every later real frame 'old'. Ours stores nothing for a refused frame."""
    verifier = signing.SignatureVerifier(SECRET)
    real = packer(SECRET, sysid=1, compid=1)
    assert verifier.refusal(heartbeat().pack(real)) is None
    forged = packer(OTHER, sysid=1, compid=1, timestamp=2**47)
    assert verifier.refusal(heartbeat().pack(forged)) == "bad_signature"
    assert verifier.streams == {(0, 1, 1): real.signing.timestamp - 1}
    for _ in range(3):
        signing.refresh_timestamp(real)
        assert verifier.refusal(heartbeat().pack(real)) is None


def test_outgoing_timestamps_follow_the_wall_clock_and_never_go_back():
    mav = packer(SECRET)
    mav.signing.timestamp = 5  # as if far behind the wall clock
    signing.refresh_timestamp(mav)
    assert abs(mav.signing.timestamp - signing.signing_timestamp()) < 10 * signing.UNITS_PER_SECOND
    ahead = signing.signing_timestamp() + 10**9
    mav.signing.timestamp = ahead
    signing.refresh_timestamp(mav)
    assert mav.signing.timestamp == ahead


def test_endpoint_with_a_key_takes_only_frames_signed_with_it(mav_peer):
    with wire.Endpoint((LOOPBACK, 0), 1, 1, signing=SECRET) as receiver, \
            wire.Endpoint((LOOPBACK, 0), 2, 1, signing=SECRET) as friend, \
            wire.Endpoint((LOOPBACK, 0), 3, 1, signing=OTHER) as stranger, \
            wire.Endpoint((LOOPBACK, 0), 4, 1) as keyless:
        sniffer = mav_peer(5, 1)
        to = receiver.address
        friend.send(heartbeat(), (LOOPBACK, sniffer.port))  # overheard before the three below
        sniffer.sock.settimeout(5)
        captured, _ = sniffer.sock.recvfrom(wire.MAX_DATAGRAM)
        for _ in range(3):
            assert friend.send(heartbeat(), to) and stranger.send(heartbeat(), to) and keyless.send(heartbeat(), to)
        sniffer.target = to
        sniffer.send_raw(captured)  # replayed: a frame the receiver never saw...
        got = []
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            got += receiver.poll(0.1)
        got += receiver.poll(0.2)
        assert [m.get_srcSystem() for m, _ in got] == [2, 2, 2]
        c = receiver.counters
        # ...but older than the three it took from the same stream: replayed.
        assert (c["bad_signature"], c["unsigned"], c["replayed"], c["received"]) == (3, 3, 1, 3), c
        # A keyless endpoint works as before: it takes signed and unsigned frames alike.
        friend.send(heartbeat(), keyless.address)
        stranger.send(heartbeat(), keyless.address)
        deadline = time.monotonic() + 5
        heard = []
        while len(heard) < 2 and time.monotonic() < deadline:
            heard += keyless.poll(0.1)
        assert sorted(m.get_srcSystem() for m, _ in heard) == [2, 3]


# ------------------------------------------------------------------ processes
def test_a_signed_flight_flies_no_unsigned_or_wrongly_signed_datagram(plant, children, mav_peer, tmp_path):
    key = keyfile(tmp_path)
    log = tmp_path / "truth.csv"
    sitl, port = plant("--scenario", "hover", "--duration", "1.5", "--key", str(key), "--log", str(log))
    address = f"{LOOPBACK}:{port}"
    assert "(signed MAVLink 2)" in sitl.output
    rogue = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    rogue.target = (LOOPBACK, port)
    rogue.send(wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, True))  # an unsigned hello
    with pytest.raises(TimeoutError):
        rogue.recv(lambda m: m.get_type() == "ATT_POS_MOCAP", timeout=0.5)  # not bound: no poses
    forger = packer(OTHER, wire.COMPANION_SYSID, wire.COMPANION_COMPID)

    unsigned = run_qfc(["inject", "loe", "--rotor", "1", "--value", "0.3", "--plant", address, "--timeout", "0.5",
                        "--no-key"], timeout=30)
    assert unsigned.returncode == 2 and "ignores unsigned requests" in unsigned.stdout, unsigned.stdout
    assert "unauthenticated" in unsigned.stderr
    signed = run_qfc(["inject", "loe", "--rotor", "2", "--value", "0.05", "--plant", address, "--key", str(key)],
                     timeout=30)
    assert signed.returncode == 0 and "accepted (plant holds 0.05)" in signed.stdout, signed.stdout

    fly = Child(["fly", "--scenario", "hover", "--duration", "1.5", "--plant", address, "--key", str(key)],
                echo=False)
    children.append(fly)
    for k in range(50):  # full thrust, unsigned and wrongly signed, stamped as early poses
        command = wire.actuator_message(2000 * k, np.ones(4), True, True)
        rogue.send(command)
        rogue.send_raw(command.pack(forger))
    # MAVProxy's `long MAV_CMD_INJECT_FAILURE 101 1 3`, unsigned and wrongly signed.
    fail_rotor_3 = mavlink2.MAVLink_command_long_message(wire.PLANT_SYSID, wire.PLANT_COMPID,
                                                         mavlink2.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 3, 0, 0, 0, 0)
    rogue.send(fail_rotor_3)
    rogue.send_raw(fail_rotor_3.pack(forger))
    assert sitl.wait(60) == 0 and fly.wait(30) == 0, sitl.output + fly.output
    got = counters(last_line(sitl.output, "wire:"))
    # hello, PARAM_SET, commands, INJECT_FAILURE
    assert got["unsigned"] >= 1 + 1 + 50 + 1 and got["bad_signature"] == 50 + 1, got
    assert got["unbound_sender"] == 0  # refused before anything looked at who sent them
    assert f"companion {LOOPBACK}:" in sitl.output
    flown = counters(last_line(fly.output, "[fly] wire:"))
    assert flown["unsigned"] == 0 and flown["bad_signature"] == 0 and flown["received"] > 700, flown
    truth = read_truth(log)
    assert len(truth["t"]) == 750
    assert np.all(truth["gamma1"] == 0.0) and np.allclose(truth["gamma2"][1:], 0.05, atol=1e-6)
    assert np.all(truth["gamma3"] == 0.0) and "FAILED" not in sitl.output  # rotor 3 never failed
    thrusts = np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])
    assert not np.any(np.all(thrusts == 10.0, axis=1))  # never the rogue's full thrust on all four rotors


def test_gcs_view_with_a_key_lands_only_on_a_signed_command(tmp_path, capsys):
    key = keyfile(tmp_path)
    _, stack = simulate("hover", duration=0.2)
    view = GcsView(stack, 0, signing=signing.read_key(key))
    gcs = f"{LOOPBACK}:{view.address[1]}"
    try:
        capsys.readouterr()
        assert qfc_main(["land", "--gcs", gcs, "--timeout", "0.5", "--no-key"]) == 2
        out = capsys.readouterr().out
        assert "no answer" in out and "ignores unsigned requests" in out
        assert stack.supervisor._land_requests == []
        assert qfc_main(["land", "--gcs", gcs, "--timeout", "3", "--key", str(key)]) == 0
        assert "NAV_LAND: ACCEPTED" in capsys.readouterr().out
        assert len(stack.supervisor._land_requests) == 1
        assert view.endpoint.counters["unsigned"] >= 1
    finally:
        view.close()


def test_a_ground_station_with_the_key_as_mavproxy_gets_it_sees_the_signed_view(tmp_path):
    """MAVProxy's `signing key PASSPHRASE` signs with SHA-256 of the passphrase: the key file's text."""
    key = keyfile(tmp_path)
    _, stack = simulate("hover", duration=0.2)
    view = GcsView(stack, 0, signing=signing.read_key(key))
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{view.address[1]}", source_system=255,
                                      source_component=190)
    try:
        conn.setup_signing(hashlib.sha256(key.read_text().strip().encode("ascii")).digest(), sign_outgoing=True)
        seen = None
        deadline = time.monotonic() + 10
        while seen is None and time.monotonic() < deadline:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == 1:
                seen = msg
        assert seen is not None, view.endpoint.counters
        assert seen.get_signed() and conn.mav.signing.goodsig_count >= 1
        assert view.endpoint.counters["unsigned"] == 0 and view.endpoint.counters["bad_signature"] == 0
    finally:
        conn.close()
        view.close()
