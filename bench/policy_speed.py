"""How long one policy decision takes: ``Policy.step`` on a typical frame, per policy (microseconds).

    .venv/bin/python bench/policy_speed.py [--repeat 2000]

The frame is an unsure one (five candidates, calibrated confidence below the operating point, yaw 45°)
on the second frame of a session, with the service's default stop rule and evidence fusion, so every
moving policy actually decides (the stop rule does not answer for it). Synthesized views are given as
already-scored numbers: this measures the state machine, not rendering. Warm-up, then ``--repeat``
timed calls; prints one markdown table (mean / median / min µs per ``step``).
"""

from __future__ import annotations

import argparse
import statistics
import time

from service.active import (
    Candidate,
    Observation,
    PolicyConfig,
    ViewScore,
    policy_from_config,
    policy_names,
)


def _view(confidence: float) -> ViewScore:
    return ViewScore(
        tuple(
            Candidate(f"p{i}", f"P{i}", 0.5 + 0.1 * i, 0.55 - 0.1 * i, confidence / (i + 1)) for i in range(5)
        )
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2000)
    args = parser.parse_args()
    config = PolicyConfig(
        stop="settled", fusion="evidence", min_confidence=0.6, unknown_below=0.02, max_steps=4, prior=0.1
    )
    first = Observation(real=_view(0.3), yaw=60.0)
    print("| policy | mean µs | median µs | min µs |")
    print("|---|---:|---:|---:|")
    for name in policy_names():
        policy = policy_from_config(name, config)
        start = policy.start()
        state, decision = policy.step(
            start, first.with_synth({d: _view(0.3) for d in policy.views_needed(start, first)})
        )
        if decision.done:  # the no-move baselines: time their single frame
            state, second = policy.start(), first
        else:
            second = Observation(real=_view(0.35), yaw=45.0, moved_deg=decision.yaw_change_deg)
        synth = {d: _view(0.3) for d in policy.views_needed(state, second)}
        obs = second.with_synth(synth)
        for _ in range(100):
            policy.step(state, obs)
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            policy.step(state, obs)
            times.append((time.perf_counter() - t0) * 1e6)
        print(
            f"| {name} | {statistics.fmean(times):.1f} | {statistics.median(times):.1f} | {min(times):.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
