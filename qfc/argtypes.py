"""Checked argument types for every verb of the command line, and the one-line user errors.

:class:`Number` is the argparse ``type`` of every numeric option: finite, of the right kind, within its range.
``OPTION_NUMBERS`` gives the range of each numeric option by its name, for whichever verb has it (``--duration``
is seconds > 0 everywhere); :func:`check_numeric_options` gives every numeric option of a parser and its
sub-parsers that was declared with a bare ``float``/``int`` its checked type (the rule for its name, else
finite), so that the verbs defined in other modules are checked the same way. :class:`Address` checks
HOST:PORT. :class:`OneLineParser` prints a usage error as one line. :class:`OptionError` is a user error found
after parsing (a port in use, an unwritable log): ``qfc`` prints it as one line naming the option.
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
from typing import NoReturn

from qfc.config import parse_address

FLOAT32_MAX = 3.4028234663852886e38  # the largest finite value a MAVLink float field holds
MAX_SECONDS = 1e6  # any time on the command line (timeouts, durations, sim times): at most ~11.6 days


class OptionError(Exception):
    """A user error tied to one command-line option, found after parsing (e.g. ``--port``: in use)."""

    def __init__(self, option: str, message: str):
        super().__init__(f"argument {option}: {message}")
        self.option = option


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``qfc VERB: error: argument --x: ...``) and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class Number:
    """An argparse type: a finite int or float in [low, high] (open at ``low`` with ``low_open``).

    ``float32`` is a value sent in a MAVLink float field: any value a float32 holds, inf and nan included
    (whoever receives it decides; ``qfc inject loe --value inf`` shows the plant's refusal).
    """

    def __init__(self, kind: type = float, low: float | None = None, high: float | None = None,
                 low_open: bool = False, float32: bool = False):
        self.kind, self.low, self.high, self.low_open, self.float32 = kind, low, high, low_open, float32
        self.__name__ = kind.__name__  # argparse names the type in its own messages

    def describe(self) -> str:
        """The range in words, e.g. "a number > 0 and <= 1e+06"."""
        what = "an integer" if self.kind is int else "a number"
        if self.float32:
            return f"{what} that fits a MAVLink float (|x| <= {FLOAT32_MAX:.4g}; inf and nan go to the receiver)"
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"<= {self.high:g}")
        return what + (" " + " and ".join(parts) if parts else " (finite)")

    def __call__(self, text: str) -> int | float:
        try:
            value = self.kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {text!r}") from None
        if self.float32:
            if math.isfinite(value) and abs(value) > FLOAT32_MAX:
                raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {text}")
            return value
        if self.kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {text}")
        low_ok = self.low is None or (value > self.low if self.low_open else value >= self.low)
        if not low_ok or (self.high is not None and value > self.high):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {text}")
        return value

    def __repr__(self) -> str:
        return f"Number({self.describe()})"


class Address:
    """An argparse type: HOST:PORT (``:PORT`` for 127.0.0.1) with a port in 1..65535 and an IPv4 host that
    resolves."""

    __name__ = "address"

    def __call__(self, text: str) -> tuple[str, int]:
        host, port = parse_address(text)
        if not 1 <= port <= 65535:
            raise argparse.ArgumentTypeError(f"port must be 1..65535 in HOST:PORT, got {text!r}")
        try:
            socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
        except (OSError, UnicodeError):
            raise argparse.ArgumentTypeError(f"cannot resolve host {host!r} in HOST:PORT {text!r}") from None
        return host, port


SECONDS = Number(float, 0.0, MAX_SECONDS, low_open=True)  # a duration or a timeout
SIM_TIME = Number(float, 0.0, MAX_SECONDS)  # a point in sim time
PORT = Number(int, 0, 65535)  # a port to bind (0: any free one)
SEED = Number(int, 0, 2**32 - 1)
COUNT = Number(int, 1)  # flights, seeds, trials, jobs
POSITIVE = Number(float, 0.0, low_open=True)
FRACTION = Number(float, 0.0, 1.0)
MAV_FLOAT = Number(float, float32=True)
FINITE = Number(float)
INTEGER = Number(int)
ADDRESS = Address()

# The checked type of each numeric option, by name, whichever verb has it.
OPTION_NUMBERS: dict[str, Number] = {
    "--duration": SECONDS, "--idle-timeout": SECONDS, "--timeout": SECONDS, "--wait": SECONDS,
    "--at": SIM_TIME, "--until": SIM_TIME, "--t0": SIM_TIME,
    "--port": PORT, "--gcs-port": PORT,
    "--seed": SEED, "--seed0": SEED,
    "--flights": COUNT, "--seeds": COUNT, "--trials": COUNT, "--jobs": COUNT,
    "--gcs-rate": Number(float, 0.0, 1000.0, low_open=True), "--refresh": Number(float, 0.0, 100.0, low_open=True),
    "--margin": Number(float, 0.0), "--loe": FRACTION, "--value": MAV_FLOAT,
    **{f"--{name}": POSITIVE for name in ("gamma-xi", "gamma-eta", "alpha-xi", "alpha-eta", "gamma-bar-xi",
                                          "alpha-bar-xi", "alpha-bar-eta", "q-xi", "q-eta")},
}


def _sub_parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _sub_parsers(sub)


def check_numeric_options(parser: argparse.ArgumentParser) -> None:
    """Give every option of ``parser`` and its sub-parsers declared with ``type=float``/``int`` its checked
    :class:`Number` (``OPTION_NUMBERS``, else finite), and every HOST:PORT option :class:`Address`."""
    for p in _sub_parsers(parser):
        for action in p._actions:
            if action.type is parse_address:
                action.type = ADDRESS
            elif action.type in (float, int):
                named = next((OPTION_NUMBERS[o] for o in action.option_strings if o in OPTION_NUMBERS), None)
                action.type = named if named is not None and named.kind is action.type else \
                    (FINITE if action.type is float else INTEGER)


def print_error(verb: str, exc: Exception) -> int:
    """Print a user error as one line on stderr; returns the exit status (2)."""
    print(f"qfc {verb}: error: {exc}", file=sys.stderr)
    return 2


def vehicle_list(text: str) -> list[int]:
    """--vehicles: drawn vehicles as a comma-separated list of draws N and runs A-B (draw 0: the nominal one)."""
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected draws like 1-10 or 1,3,5-7") from None
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(f"{text!r}: a run A-B needs 0 <= A <= B")
        out += [v for v in range(lo, hi + 1) if v not in out]
    return out
