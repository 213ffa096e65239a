"""``qfc inject``: fault injection into a running plant over MAVLink, as a ground station would; and ``qfc land``:
MAV_CMD_NAV_LAND to a companion's GCS port. :class:`GcsClient` is the ground-station end of both: it takes
answers from its peer only, and with a signing key signs what it sends (on a link id of its own, so that two
ground tools with the same system and component ids are two signing streams) and refuses unsigned answers."""

from __future__ import annotations

import secrets
import time

import numpy as np

from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2


class NoAnswerError(Exception):
    pass


class GcsClient:
    """A ground station's MAVLink link to one peer (a plant, or a companion's GCS view): send, await the answer,
    keep the STATUSTEXT that came with it."""

    def __init__(self, peer: tuple[str, int], timeout: float, signing: bytes | None = None):
        peer = wire.resolve(peer)
        self.endpoint = wire.Endpoint(("127.0.0.1" if peer[0].startswith("127.") else "0.0.0.0", 0),
                                      wire.GCS_SYSID, wire.GCS_COMPID, peer=peer, peer_only=True, signing=signing,
                                      link_id=1 + secrets.randbelow(255))
        self.timeout = timeout
        self.texts: list[str] = []

    def close(self) -> None:
        self.endpoint.close()

    def _wait(self, match) -> mavlink2.MAVLink_message:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            for msg, _ in self.endpoint.poll(max(0.0, min(0.1, deadline - time.monotonic()))):
                if msg.get_type() == "STATUSTEXT":
                    self.texts.append(msg.text)
                elif match(msg):
                    # Collect the STATUSTEXT that explains a refusal, which may trail the answer.
                    end = time.monotonic() + 0.05
                    while time.monotonic() < end:
                        self.texts += [m.text for m, _ in self.endpoint.poll(0.01) if m.get_type() == "STATUSTEXT"]
                    return msg
        raise NoAnswerError

    def set_param(self, name: str, value: float) -> tuple[bool, float]:
        """PARAM_SET; (accepted, the value the plant holds now). Accepted: the plant holds the value sent (as a
        float32) and said no "NAME refused"."""
        texts_before = len(self.texts)
        self.endpoint.send(mavlink2.MAVLink_param_set_message(
            wire.PLANT_SYSID, wire.PLANT_COMPID, name.encode(), float(value), mavlink2.MAV_PARAM_TYPE_REAL32))
        ans = self._wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)
        held = float(ans.param_value)
        refused = any(t.startswith(f"{name} refused") for t in self.texts[texts_before:])
        return bool(np.isfinite(value) and held == float(np.float32(value)) and not refused), held

    def inject_failure(self, failure_type: int, rotor: int) -> int:
        self.endpoint.send(mavlink2.MAVLink_command_long_message(
            wire.PLANT_SYSID, wire.PLANT_COMPID, mavlink2.MAV_CMD_INJECT_FAILURE, 0,
            mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, failure_type, rotor, 0, 0, 0, 0))
        ans = self._wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_INJECT_FAILURE)
        return ans.result


NO_ANSWER_HINT = {True: ", with the same key?", False: "? one with a signing key ignores unsigned requests"}
RESULTS = {v: k.removeprefix("MAV_RESULT_") for k, v in vars(mavlink2).items() if k.startswith("MAV_RESULT_")
           and isinstance(v, int)}


def run_inject(args, signing: bytes | None = None) -> int:
    """``qfc inject loe|off|clear``: 0 if the plant accepted everything, 1 if it refused, 2 if nothing answered."""
    inj = GcsClient(args.plant, args.timeout, signing)
    ok = True
    try:
        if args.fault == "loe":
            r = args.rotor
            if args.at is None and args.until is None:
                steps = [(f"LOE{r}", args.value)]
            else:
                steps = [(f"LOE{r}_AT", args.at if args.at is not None else 0.0),
                         (f"LOE{r}_END", args.until if args.until is not None else -1.0),
                         (f"LOE{r}_VAL", args.value)]
            for name, value in steps:
                accepted, now = inj.set_param(name, value)
                print(f"PARAM {name} = {value:g}: {'accepted' if accepted else 'REFUSED'} (plant holds {now:g})")
                ok &= accepted
                if not accepted:
                    break
        else:
            failure_type = mavlink2.FAILURE_TYPE_OFF if args.fault == "off" else mavlink2.FAILURE_TYPE_OK
            rotor = args.rotor or 0
            result = inj.inject_failure(failure_type, rotor)
            what = f"rotor {rotor}" if rotor else "all rotors"
            print(f"INJECT_FAILURE {args.fault} {what}: {RESULTS.get(result, result)}")
            ok = result == mavlink2.MAV_RESULT_ACCEPTED
    except NoAnswerError:
        print(f"qfc inject: no answer from a plant at {args.plant[0]}:{args.plant[1]} within {args.timeout:g} s "
              f"(is `qfc sitl` running there{NO_ANSWER_HINT[signing is not None]})")
        return 2
    finally:
        for text in inj.texts:
            print(f"plant says: {text}")
        inj.close()
    return 0 if ok else 1


def run_land(args, signing: bytes | None = None) -> int:
    """``qfc land``: COMMAND_LONG MAV_CMD_NAV_LAND to the companion's GCS view, as QGroundControl sends it."""
    link = GcsClient(args.gcs, args.timeout, signing)
    try:
        link.endpoint.send(mavlink2.MAVLink_command_long_message(
            wire.COMPANION_SYSID, mavlink2.MAV_COMP_ID_AUTOPILOT1, mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
        ans = link._wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_NAV_LAND)
        print(f"NAV_LAND: {RESULTS.get(ans.result, ans.result)}")
        return 0 if ans.result == mavlink2.MAV_RESULT_ACCEPTED else 1
    except NoAnswerError:
        print(f"qfc land: no answer from a companion's GCS port at {args.gcs[0]}:{args.gcs[1]} within "
              f"{args.timeout:g} s (is `qfc fly --gcs-port {args.gcs[1]}` running"
              f"{NO_ANSWER_HINT[signing is not None]})")
        return 2
    finally:
        for text in link.texts:
            print(f"companion says: {text}")
        link.close()
