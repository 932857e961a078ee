"""Measure codec encode/decode time per frame (median of repeated runs) so regressions in the hot path show."""

from __future__ import annotations

import statistics
import timeit
from typing import Callable

from gateway.codec import GatewayDatabase, Lamps, SensorStatus, ValveState

REPEAT = 7
NUMBER = 2000


def per_call_us(fn: Callable[[], object], number: int = NUMBER, repeat: int = REPEAT) -> float:
    """Median time of one call of ``fn`` in microseconds."""
    runs = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(runs) / number * 1e6


def measure() -> dict[str, float]:
    """Microseconds per frame for each encoder and decoder, plus cantools strict=True vs False for one message."""
    db = GatewayDatabase()
    joy = db.encode_joystick(0.5, -0.25, {1: 1})
    sensor = db.encode_sensor(1, 0.7345, SensorStatus.OK, 5)
    valve = db.encode_valve(0, 420, ValveState.EXTEND, False, 3)
    bad_crc = (sensor.arbitration_id, sensor.data[:7] + bytes((sensor.data[7] ^ 1,)))
    message = db.db.get_message_by_name("ValveBoomSetpoint")
    raw = {"SpoolCommand": 420, "ValveState": 1, "FailSafe": 0, "Counter": 3, "Crc": 0}
    return {
        "decode BJM1": per_call_us(lambda: db.decode(*joy)),
        "decode sensor": per_call_us(lambda: db.decode(*sensor)),
        "decode valve": per_call_us(lambda: db.decode(*valve)),
        "decode bad CRC": per_call_us(lambda: db.decode(*bad_crc)),
        "decode unknown id": per_call_us(lambda: db.decode(0x18FEF100, bytes(8))),
        "encode_joystick": per_call_us(lambda: db.encode_joystick(0.5, -0.25, {1: 1})),
        "encode_sensor": per_call_us(lambda: db.encode_sensor(1, 0.7345, SensorStatus.OK, 5)),
        "encode_valve": per_call_us(lambda: db.encode_valve(0, 420, ValveState.EXTEND, False, 3)),
        "encode_status": per_call_us(lambda: db.encode_status(3, 0, 1, 0.75, 5.1, -1.2, 0, 0)),
        "encode_counters": per_call_us(lambda: db.encode_counters({0: 3})),
        "encode_dm1 1 DTC": per_call_us(lambda: db.encode_dm1(Lamps(amber_warning=1), [(523000, 2, 1)])),
        "encode_dm1 3 DTC (BAM)": per_call_us(lambda: db.encode_dm1(Lamps(), [(1, 2, 3), (4, 5, 6), (7, 8, 9)])),
        "cantools encode strict=True": per_call_us(lambda: message.encode(raw, scaling=False, padding=True)),
        "cantools encode strict=False": per_call_us(
            lambda: message.encode(raw, scaling=False, padding=True, strict=False)),
    }


def main() -> None:
    """Print the table."""
    for name, us in measure().items():
        print(f"{name:32s} {us:7.1f} us")


if __name__ == "__main__":
    main()
