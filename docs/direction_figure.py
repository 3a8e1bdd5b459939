"""Draw docs/direction.png (the robot-centric left/right convention, seen from above) and
docs/direction_pitch.png (its pitch twin, up/down, seen from the side).

python docs/direction_figure.py
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

W, H = 1040, 540
INK, BLUE, RED, GREY = (40, 40, 40), (200, 110, 30), (40, 40, 200), (170, 170, 170)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def text(
    img: np.ndarray, s: str, xy: tuple[int, int], scale: float = 0.55, color=INK, thick: int = 1
) -> None:
    cv2.putText(img, s, xy, FONT, scale, color, thick, cv2.LINE_AA)


def arcs(
    img: np.ndarray, centre: tuple[int, int], r: int, spans: tuple[tuple[int, int, tuple[int, int, int]], ...]
) -> None:
    """Arrows along the circle (just outside it) from ``start`` to ``end`` degrees, one per span."""
    cx, cy = centre
    for start, end, color in spans:
        pts = [
            (int(cx + (r + 26) * math.cos(math.radians(t))), int(cy + (r + 26) * math.sin(math.radians(t))))
            for t in np.linspace(start, end, 12)
        ]
        cv2.polylines(img, [np.array(pts, np.int32)], False, color, 2, cv2.LINE_AA)
        cv2.arrowedLine(img, pts[-2], pts[-1], color, 2, cv2.LINE_AA, tipLength=1.0)


def legend(img: np.ndarray, title: str, lines: list[tuple[str, tuple[int, int, int]]]) -> None:
    """The text column on the right."""
    x0 = 560
    text(img, title, (x0, 60), 0.8, INK, 2)
    for i, (s, color) in enumerate(lines):
        text(img, s, (x0, 100 + 26 * i), 0.5, color)


def yaw_figure() -> Path:
    img = np.full((H, W, 3), 255, np.uint8)
    cx, cy, r = 300, 250, 190
    # The circle the robot drives along, around the person.
    cv2.circle(img, (cx, cy), r, GREY, 1, cv2.LINE_AA)
    # Head seen from above, nose turned 30° towards the camera's right (the image's right).
    cv2.circle(img, (cx, cy), 34, INK, 2, cv2.LINE_AA)
    nose = math.radians(90 - 30)  # 90° = straight at the camera (down in this drawing)
    tip = (int(cx + 58 * math.cos(nose)), int(cy + 58 * math.sin(nose)))
    cv2.arrowedLine(img, (cx, cy), tip, INK, 3, cv2.LINE_AA, tipLength=0.35)
    text(img, "person (top view), nose turned", (cx - 130, cy - 70))
    text(img, "to the robot's right: yaw +30", (cx - 130, cy - 48))

    def robot(angle_deg: float, label: str, color: tuple[int, int, int]) -> tuple[int, int]:
        a = math.radians(angle_deg)
        p = (int(cx + r * math.cos(a)), int(cy + r * math.sin(a)))
        cv2.circle(img, p, 14, color, -1, cv2.LINE_AA)
        look = (int(p[0] + 40 * (cx - p[0]) / r), int(p[1] + 40 * (cy - p[1]) / r))
        cv2.arrowedLine(img, p, look, color, 2, cv2.LINE_AA, tipLength=0.3)
        # Side robots' labels go outside the arcs drawn below them.
        dx = {INK: -50, BLUE: 22, RED: -130}[color]
        dy = 50 if color == INK else 0
        text(img, label, (p[0] + dx, p[1] + dy), 0.5, color)
        return p

    robot(90, "robot R (camera on face)", INK)
    robot(60, "after 'right'", BLUE)
    robot(120, "after 'left'", RED)
    # Arc arrows along the circle.
    arcs(img, (cx, cy), r, ((86, 64, BLUE), (94, 116, RED)))

    legend(
        img,
        "Convention",
        [
            ("pose.yaw > 0: nose towards the IMAGE's right", INK),
            ("(the robot's right when its camera faces the person)", INK),
            ("", INK),
            ("action 'right' = the robot's own right:", BLUE),
            ("  it walks to where the nose points,", BLUE),
            ("  the view becomes more frontal,", BLUE),
            ("  yaw_change_deg < 0 (+30 -> +15)", BLUE),
            ("", INK),
            ("action 'left': yaw_change_deg > 0,", RED),
            ("  the view turns towards profile", RED),
            ("", INK),
            ("Datasets' pan signs differ: loaders use", INK),
            ("the manifest column nose_points_to.", INK),
        ],
    )
    out = Path(__file__).with_name("direction.png")
    cv2.imwrite(str(out), img)
    return out


def pitch_figure() -> Path:
    """Side view: the face looks up 30°; the camera moves on a vertical circle around the head."""
    img = np.full((H, W, 3), 255, np.uint8)
    cx, cy, r = 250, 270, 190
    cv2.circle(img, (cx, cy), r, GREY, 1, cv2.LINE_AA)
    # Head seen from the side, facing right (towards the camera), looking up 30°.
    cv2.circle(img, (cx, cy), 34, INK, 2, cv2.LINE_AA)
    gaze = math.radians(-30)  # image y grows downwards: -30° points up-right
    tip = (int(cx + 58 * math.cos(gaze)), int(cy + 58 * math.sin(gaze)))
    cv2.arrowedLine(img, (cx, cy), tip, INK, 3, cv2.LINE_AA, tipLength=0.35)
    text(img, "person (side view), face", (cx - 150, cy - 80))
    text(img, "looking up: pitch +30", (cx - 150, cy - 58))

    def camera(angle_deg: float, label: str, color: tuple[int, int, int], dx: int, dy: int) -> None:
        a = math.radians(angle_deg)
        p = (int(cx + r * math.cos(a)), int(cy + r * math.sin(a)))
        cv2.rectangle(img, (p[0] - 12, p[1] - 9), (p[0] + 12, p[1] + 9), color, -1, cv2.LINE_AA)
        look = (int(p[0] + 40 * (cx - p[0]) / r), int(p[1] + 40 * (cy - p[1]) / r))
        cv2.arrowedLine(img, p, look, color, 2, cv2.LINE_AA, tipLength=0.3)
        text(img, label, (p[0] + dx, p[1] + dy), 0.5, color)

    camera(0, "camera (at head height)", INK, -215, 45)
    camera(-30, "after 'up'", BLUE, 20, -10)
    camera(30, "after 'down'", RED, 20, 20)
    arcs(img, (cx, cy), r, ((-4, -26, BLUE), (4, 26, RED)))

    legend(
        img,
        "Pitch convention",
        [
            ("pose.pitch > 0: the face looks UP", INK),
            ("(Pointing'04's tilt label has the same sign)", INK),
            ("", INK),
            ("action 'up' = the camera rises on a circle", BLUE),
            ("  around the head, towards where the face", BLUE),
            ("  looks: the view becomes more frontal,", BLUE),
            ("  pitch_change_deg < 0 (+30 -> +15)", BLUE),
            ("", INK),
            ("action 'down': pitch_change_deg > 0", RED),
            ("", INK),
            ("Only robots that declare axes=yaw,pitch", INK),
            ("get up/down; one axis per answer,", INK),
            ("reported back as moved_pitch_deg.", INK),
        ],
    )
    out = Path(__file__).with_name("direction_pitch.png")
    cv2.imwrite(str(out), img)
    return out


def main() -> None:
    for out in (yaw_figure(), pitch_figure()):
        print(out)


if __name__ == "__main__":
    main()
