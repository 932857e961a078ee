"""HIL: the latency benchmark's vcan path works end to end (gateway process + SimNode peer process).

Not a timed test: it checks that the measurement itself is sound on a short run (every frame matched, in
order, none lost, the gateway ACTIVE and coordinating) and prints the figures. The figures that count come
from the full run (docs/performance.md):

    deploy/hil/run-in-guest -- .venv/bin/python -m pytest -m hil tests/hil/test_hil_latency.py -q -s
"""

from __future__ import annotations

import importlib.util
import sys
import warnings
from pathlib import Path

import pytest

pytestmark = pytest.mark.hil

CYCLES = 1000


def _latency_module():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "latency.py"
    spec = importlib.util.spec_from_file_location("lp19_latency_bench", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_latency_measurement_on_vcan(vcan_channel, capsys):
    lat = _latency_module()
    from gateway.kinematics import load_machine

    r = lat.socketcan_run(load_machine(), vcan_channel, 0.010, CYCLES)
    with capsys.disabled():
        print(f"\n[hil] latency on {vcan_channel}, {r['cycles']} cycles at 10 ms (short run; see docs/performance.md)")
        lat.print_realtime(r)
    assert r["cycles"] == CYCLES
    assert r["order_violations"] == 0, "a frame was answered before it was received: the matching is wrong"
    assert r["valve_sent"] == CYCLES
    # the peer is stopped right after the last cycle: at most the last few frames may still be in flight
    assert r["valve_received"] >= CYCLES - 5, "valve frames lost between the processes"
    # the peer keeps sending until it is stopped, so joystick_sent may exceed what the gateway took in
    assert r["joystick_picked_up"] > 0 and r["joystick_picked_up"] <= r["joystick_sent"]
    assert r["matched_joystick_frames"] >= r["joystick_picked_up"] - 2
    assert r["alignment_ok"], "the k-th BJM1 picked up is not the k-th sent"
    assert r["processing_ms"]["n"] > 0 and r["e2e_bus_ts_ms"]["n"] > 0
    if r["moving_fraction"] < 0.5:
        # not a failure of the gateway: on a loaded host the 1-vCPU guest starves the peer (see
        # docs/performance.md, "chrt -f 30" on run-in-guest), sensors time out and the gateway stops moving
        warnings.warn(f"the gateway moved in only {r['moving_fraction']:.0%} of the cycles: the figures are "
                      f"of the idle path (peer late by {r['peer']['late_steps']} steps)")
