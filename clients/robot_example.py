"""A short robot controller: drive ``/v1/next-move`` through the SDK until the service answers.

The "robot" is a :class:`~evaluation.simulator.VirtualRobot` over a ``manifest.csv`` dataset: its camera
frame is the dataset image at its current position, and a move of Δ yields the neighbouring view. On a
real robot, replace ``robot.current`` with the camera frame and ``robot.move`` with the motion command
(turn ``yaw_change_deg`` into an arc around the person: ``action`` names the robot's own side).

    python -m clients.robot_example --identity person02 --yaw 45 [--dataset DIR] [--url URL]
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

from clients.sdk import ActiveFaceClient, NextMoveResponse
from evaluation.datasets import Dataset, load_manifest
from evaluation.simulator import VirtualRobot

__all__ = ["control_loop", "main"]

DEFAULT_DATASET = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "pointing04"


def control_loop(client: ActiveFaceClient, robot: VirtualRobot, *, max_frames: int = 10) -> NextMoveResponse:
    """Send frames until ``done``; returns the final answer. Prints one line per decision."""
    session_id: str | None = None
    moved: float | None = None
    blocked = False
    for _ in range(max_frames):
        frame = robot.current.path
        answer = client.next_move(frame, session_id=session_id, moved_deg=moved, moved=not blocked)
        who = answer.identity.name if answer.identity else "unknown"
        print(
            f"{frame.name}: {answer.action:<5} {answer.yaw_change_deg:+5.1f}°  {who} frc={answer.frc:.2f} "
            f"confidence={answer.confidence or 0.0:.2f} step={answer.step} reason={answer.reason}"
        )
        if answer.done:
            return answer
        session_id = answer.session_id
        move = robot.move(answer.yaw_change_deg)  # a real robot: arc around the person, then report
        moved, blocked = move.moved_deg, move.could_not_move
    raise RuntimeError(f"no answer within {max_frames} frames")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clients.robot_example", description=__doc__)
    parser.add_argument("--url", default="http://127.0.0.1:8080")
    parser.add_argument("--api-key", default=os.environ.get("ACTIVEFACE_API_KEY"))
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET, help="folder with a manifest.csv")
    parser.add_argument("--identity", default="person02")
    parser.add_argument("--series", default="1")
    parser.add_argument("--tilt", type=float, default=0.0)
    parser.add_argument(
        "--yaw", type=float, default=45.0, help="start view (yaw > 0: nose to the image's right)"
    )
    args = parser.parse_args(argv)
    dataset: Dataset = load_manifest(args.dataset / "manifest.csv")
    start = dataset.lookup(args.identity, args.series, tilt_deg=args.tilt, yaw_deg=args.yaw)
    if start is None:
        parser.error(f"no image of {args.identity} series {args.series} at tilt {args.tilt} yaw {args.yaw}")
    with ActiveFaceClient(args.url, api_key=args.api_key) as client:
        control_loop(client, VirtualRobot(dataset, start=start))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
