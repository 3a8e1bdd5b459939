"""Scripted yaw-only sessions of every policy, for the replay test of issue 15 (``axes=yaw`` unchanged).

Only the public API that existed before the pitch axis is used, so the same code ran on main before
the change and wrote ``tests/fixtures/yaw_only_decisions.json``:

    PYTHONPATH=/path/to/main-before-issue-15 python -m tests.service.active.yaw_replay --write

Every frame is drawn from a splitmix-style hash of (episode, frame, Δ), so a run is deterministic.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

from service.active import Candidate, Observation, ViewScore, get_policy, policy_names

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "yaw_only_decisions.json"

# Option sets each policy is replayed under: the paper's rule, and the service's calibrated one.
OPTION_SETS: tuple[dict[str, Any], ...] = (
    {},
    {"max_steps": 4, "fusion": "sum_similarity", "side": "combined"},
    {
        "fusion": "evidence",
        "stop": "settled",
        "min_confidence": 0.7,
        "unknown_below": 0.05,
        "evidence_weight": 0.5,
        "prior": 0.1,
    },
)
EPISODES_PER_SET = 12


def _unit(*key: object) -> float:
    """A deterministic number in [0, 1) from ``key``."""
    digest = hashlib.sha256(repr(key).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def _score(*key: object) -> ViewScore:
    people = ("alice", "bob", "carol")
    cands = []
    for i, pid in enumerate(people):
        frc = round(_unit(*key, pid), 4) * (1.0 if i == 0 else 0.8)
        conf = round(_unit(*key, pid, "c"), 4)
        cands.append(Candidate(pid, pid.title(), round(1.0 - frc, 6), frc, conf))
    return ViewScore(tuple(cands))


def _observation(episode: int, frame: int, *, moved: float | None, cnm: bool) -> Observation:
    if _unit(episode, frame, "face") < 0.1:
        return Observation.no_face(moved_deg=moved, could_not_move=cnm)
    yaw = None if _unit(episode, frame, "pose") < 0.1 else round(-90 + 180 * _unit(episode, frame, "yaw"), 1)
    return Observation(real=_score(episode, frame), yaw=yaw, moved_deg=moved, could_not_move=cnm)


def replay() -> list[dict[str, Any]]:
    """Every (policy, option set, episode): the decisions' dicts, frame by frame."""
    out: list[dict[str, Any]] = []
    for name in policy_names():
        for set_index, options in enumerate(OPTION_SETS):
            policy = get_policy(name, **options)
            for e in range(EPISODES_PER_SET):
                episode = set_index * 1000 + e
                state = policy.start(seed=episode)
                moved: float | None = None
                cnm = False
                decisions = []
                for frame in range(20):
                    obs = _observation(episode, frame, moved=moved, cnm=cnm)
                    deltas = policy.views_needed(state, obs)
                    obs = obs.with_synth({d: _score(episode, frame, d) for d in deltas})
                    state, decision = policy.step(state, obs)
                    decisions.append(decision.to_dict())
                    if decision.done:
                        break
                    # The robot: as asked, a different angle, refused, or unasked motion after "stay".
                    roll = _unit(episode, frame, "robot")
                    asked = decision.yaw_change_deg
                    moved, cnm = None, False
                    if asked != 0 and roll < 0.15:
                        cnm = True
                    elif asked != 0 and roll < 0.35:
                        moved = round(asked * 1.3, 3)
                    elif asked == 0 and roll < 0.2:
                        moved = 5.0
                out.append({"policy": name, "options": options, "episode": e, "decisions": decisions})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--write", action="store_true", help=f"write {FIXTURE}")
    args = parser.parse_args()
    data = replay()
    if args.write:
        FIXTURE.write_text(json.dumps(data, indent=None, separators=(",", ":")) + "\n")
        print(f"wrote {FIXTURE}: {sum(len(r['decisions']) for r in data)} decisions")
    else:
        print(json.dumps(data[:1], indent=1))


if __name__ == "__main__":
    main()
