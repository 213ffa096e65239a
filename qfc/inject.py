"""``qfc inject``: fault injection into a running plant over MAVLink, as a ground station would."""

from __future__ import annotations

import time

from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2


class NoAnswerError(Exception):
    pass


class Injector:
    def __init__(self, plant: tuple[str, int], timeout: float):
        self.endpoint = wire.Endpoint(("127.0.0.1" if plant[0].startswith("127.") else "0.0.0.0", 0),
                                      wire.GCS_SYSID, wire.GCS_COMPID, peer=plant)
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
        self.endpoint.send(mavlink2.MAVLink_param_set_message(
            wire.PLANT_SYSID, wire.PLANT_COMPID, name.encode(), float(value), mavlink2.MAV_PARAM_TYPE_REAL32))
        ans = self._wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)
        return abs(ans.param_value - value) <= 1e-6 * max(1.0, abs(value)), ans.param_value

    def inject_failure(self, failure_type: int, rotor: int) -> int:
        self.endpoint.send(mavlink2.MAVLink_command_long_message(
            wire.PLANT_SYSID, wire.PLANT_COMPID, mavlink2.MAV_CMD_INJECT_FAILURE, 0,
            mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, failure_type, rotor, 0, 0, 0, 0))
        ans = self._wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_INJECT_FAILURE)
        return ans.result


RESULTS = {v: k.removeprefix("MAV_RESULT_") for k, v in vars(mavlink2).items() if k.startswith("MAV_RESULT_")
           and isinstance(v, int)}


def run_inject(args) -> int:
    inj = Injector(args.plant, args.timeout)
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
              "(is `qfc sitl` running there?)")
        return 2
    finally:
        for text in inj.texts:
            print(f"plant says: {text}")
        inj.close()
    return 0 if ok else 1
