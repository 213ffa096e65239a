"""tools/soak.py for half a minute: the real plant, companion and recorder on 127.0.0.1 (free ports, a fresh signing
key), one 10 % loss injected and cleared with `qfc inject`, the table printed with every section, exit status 0.

The flight is the hover with the baseline companion (a scenario file based on `hover`) and a 10 % loss, which it
rides out (a 20 % loss tips the baseline over even in lockstep): this tests the tool, not the machine. The default
companion needs about three times the baseline's CPU per tick (~1.3 ms of the 2 ms pose period on a 2-core test
machine), so on a loaded machine its real-time flights miss most deadlines; whether the product survives its faults
there is what the 30-minute soak itself reports.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SECTIONS = ("-- resources", "-- missed deadlines per minute", "-- injections", "-- recording complete",
            "-- vehicle", "-- exit codes", "== verdict: PASS")


def section(text: str, title: str) -> list[str]:
    """The lines of the table's section ``-- title...`` up to the next section."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"-- {title}"))
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith(("-- ", "== "))), len(lines))
    return lines[start + 1:end]


def test_short_soak_prints_every_section_and_passes(tmp_path: Path) -> None:
    scenario = tmp_path / "hover_baseline.toml"
    scenario.write_text('[scenario]\nbase = "hover"\ndescription = "hover, baseline companion"\n'
                        'companion = "baseline"\n')
    out = tmp_path / "soak"
    done = subprocess.run([sys.executable, str(REPO / "tools" / "soak.py"), "--minutes", "0.5", "--fault-every", "0.2",
                           "--loe", "0.1", "--out", str(out), "--scenario", str(scenario)],
                          capture_output=True, text=True, timeout=85, cwd=tmp_path)
    text = done.stdout
    assert done.returncode == 0, text[-6000:] + done.stderr[-2000:]
    for title in SECTIONS:
        assert title in text, f"{title!r} missing from:\n{text}"
    # resources: a row per process with its RSS at start and end
    rows = section(text, "resources")
    for name in ("plant", "companion", "recorder"):
        assert any(ln.split()[:1] == [name] and "no samples" not in ln for ln in rows), rows
    # one minute row with ticks, and the exit line's totals beside the recording's
    rows = section(text, "missed deadlines")
    assert any(ln.split()[:2] == ["0", "0-30"] for ln in rows), rows
    assert any("fly exit line" in ln for ln in rows), rows
    # the injection and its clear, both exit 0
    rows = section(text, "injections")
    assert any("qfc inject loe --rotor 1 --value 0.1" in ln and ln.split()[1] == "0" for ln in rows), rows
    assert any("qfc inject clear --rotor 1" in ln and ln.split()[1] == "0" for ln in rows), rows
    # the recording: every key ok, the file read to its footer
    rows = section(text, "recording complete")
    for key in ("state", "reference", "estimate", "thrust", "mode", "loop", "truth", "companion"):
        row = next(ln for ln in rows if ln.split()[:1] == [key])
        assert row.rstrip().endswith("ok") or "ok   (all its keys)" in row, row
    assert any("read to the footer and closing magic, CRCs valid" in ln for ln in rows), rows
    assert "vehicle lost: no" in section(text, "vehicle")
    rows = section(text, "exit codes")
    for name in ("plant", "companion", "recorder"):
        assert f"{name:<10} 0" in rows, rows
    for produced in ("flight.mcap", "truth.csv", "resources.csv", "soak-table.txt", "mavlink.key"):
        assert (out / produced).is_file(), produced
