"""``activeface eval --url``: the same episodes through a running service's HTTP API, via the SDK.

Per protocol the gallery is enrolled over HTTP (``POST /v1/persons`` and ``/faces`` with the image
files), every episode is a robot session on ``POST /v1/next-move`` (the server runs detection, pose,
synthesis and the policy), the oracle judges real frames with ``POST /v1/recognize``, and the persons
created are deleted afterwards. The virtual robot, protocols, metrics and report are the in-process
ones, so the two paths are directly comparable.

Differences from the in-process run, stated in the report's notes:

* ``/v1/next-move`` takes ``policy``, ``theta_deg``, ``max_steps``, ``threshold_t``, ``fusion``,
  ``side``, ``stop``, ``unknown_below`` and ``axes``; configurations needing other options
  (``early_stop``) are skipped. The server's own settings (target FAR, calibration, the pitch step
  ``ACTIVEFACE_PITCH_THETA_DEG``) apply, not this process's.
* Closed-set accuracy (the nearest person is right, named or not) reads the answers' ``candidates``,
  which the server lists even when ``identity`` is null: the same rule as in-process.
* The server seeds ``random`` sessions itself, so that baseline does not replay.
* Persons already in the server's gallery stay there and act as distractors.

Downscaled queries (protocol (c)) are sent as lossless PNG of the downscaled pixels; other frames as
the dataset's own files.
"""

from __future__ import annotations

import logging
import secrets
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from clients.sdk import ActiveFaceClient, APIError, InvalidInput
from evaluation.datasets import Dataset, DatasetImage
from evaluation.episode import reported
from evaluation.metrics import Outcome
from evaluation.protocols import Split
from evaluation.runner import ProtocolResult, evaluate_backend
from evaluation.simulator import VirtualRobot
from evaluation.specs import EvalConfig, PolicySpec
from service.active import Observation

__all__ = ["REMOTE_OPTIONS", "RemoteBackend", "RemoteUnavailableError", "check_url", "run_remote"]

logger = logging.getLogger(__name__)

#: Policy options ``/v1/next-move`` accepts on a session's first frame.
REMOTE_OPTIONS = frozenset({"threshold_t", "fusion", "side", "stop", "unknown_below", "axes"})
_MAX_FRAMES = 64


class RemoteUnavailableError(RuntimeError):
    """``--url`` cannot run: a bad URL, or the service cannot be reached or lacks a route it needs."""


def check_url(url: str) -> None:
    """Refuse anything but an http(s) URL before any work starts."""
    if not url.startswith(("http://", "https://")):
        raise RemoteUnavailableError(f"--url must be an http(s) URL, got {url!r}")


class RemoteBackend:
    """One protocol's episodes over HTTP (an :class:`evaluation.runner.EpisodeBackend`).

    Usage::

        with ActiveFaceClient(url) as client:
            backend = RemoteBackend(client=client, dataset=ds, split=split, theta=15.0)
            try:
                result = evaluate_backend(ds, split, backend, config)
            finally:
                backend.close()
    """

    def __init__(self, *, client: ActiveFaceClient, dataset: Dataset, split: Split, theta: float) -> None:
        self._client = client
        self._dataset = dataset
        self._theta = theta
        self._scale = split.protocol.query_scale
        self._judged: dict[Path, tuple[bool, bool]] = {}
        self._frames: dict[Path, bytes] = {}
        self.notes: list[str] = []
        self.server_threshold: float | None = None
        existing = client.list_persons(limit=1).total
        if existing:
            self.notes.append(f"the server's gallery already held {existing} persons (distractors)")
        # A run tag in every name keeps concurrent evaluations (and leftovers) apart.
        tag = secrets.token_hex(3)
        self._identity_of: dict[str, str] = {}
        person_of: dict[str, str] = {}
        self.gallery_faces = 0
        self.gallery_without_face = 0
        for img in split.gallery:
            if img.identity not in person_of:
                person = client.create_person(
                    f"eval-{tag}-{img.identity}", metadata={"evaluation": tag, "identity": img.identity}
                )
                person_of[img.identity] = person.id
                self._identity_of[person.id] = img.identity
            try:
                client.add_face(person_of[img.identity], img.path)
                self.gallery_faces += 1
            except InvalidInput as exc:  # e.g. no_face: the in-process run skips these too
                logger.warning("gallery image %s not enrolled: %s", img.path.name, exc)
                self.gallery_without_face += 1
        self.gallery_persons = len(person_of)
        self._enrolled_identities = frozenset(self._identity_of.values())

    def close(self) -> None:
        """Delete the persons this backend enrolled (best effort)."""
        for person_id in self._identity_of:
            try:
                self._client.delete_person(person_id)
            except APIError as exc:
                logger.warning("could not delete evaluation person %s: %s", person_id, exc)

    def _frame(self, image: DatasetImage) -> Path | bytes:
        if self._scale == 1.0:
            return image.path
        if image.path not in self._frames:
            pixels = cv2.imread(str(image.path), cv2.IMREAD_COLOR)
            if pixels is None:
                raise FileNotFoundError(f"cannot read {image.path}")
            h, w = pixels.shape[:2]
            size = (max(1, round(w * self._scale)), max(1, round(h * self._scale)))
            small = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
            ok, encoded = cv2.imencode(".png", small)
            if not ok:
                raise ValueError(f"cannot encode {image.path}")
            self._frames[image.path] = np.asarray(encoded).tobytes()
        return self._frames[image.path]

    def _is(self, person_id: str | None, identity: str) -> bool:
        return person_id is not None and self._identity_of.get(person_id) == identity

    def judge(self, image: DatasetImage, identity: str) -> tuple[bool, bool]:
        if image.path not in self._judged:
            reply = self._client.recognize(self._frame(image))
            if self.server_threshold is None:
                self.server_threshold = reply.threshold
                self.notes.append(f"the server's recognition threshold is {reply.threshold:g}")
            faces = reply.faces
            found = faces[0].identity if faces else None  # largest face first, as in-process
            nearest = faces[0].candidates[0] if faces and faces[0].candidates else None
            correct = self._is(found.person_id if found else None, identity)
            closed = self._is(nearest.person_id if nearest else None, identity)
            self._judged[image.path] = (correct, closed)
        return self._judged[image.path]

    def unsupported(self, spec: PolicySpec) -> str | None:
        extra = sorted(set(spec.option_dict()) - REMOTE_OPTIONS)
        return f"/v1/next-move takes no {', '.join(extra)}" if extra else None

    def run(self, spec: PolicySpec, max_steps: int, query: DatasetImage) -> Outcome:
        options = spec.option_dict()
        robot = VirtualRobot(self._dataset, start=query)
        image = query
        reply = self._client.next_move(
            self._frame(image),
            policy=spec.name,
            theta_deg=self._theta,
            max_steps=max_steps,
            threshold_t=options.get("threshold_t"),
            fusion=options.get("fusion"),
            side=options.get("side"),
            stop=options.get("stop"),
            unknown_below=options.get("unknown_below"),
            axes=options.get("axes"),
        )
        detected = reply.real_frc is not None
        for _ in range(_MAX_FRAMES):
            if reply.done:
                break
            report = Observation()  # only its move fields are sent; the server sees the frame itself
            result = robot.act(yaw_change_deg=reply.yaw_change_deg, pitch_change_deg=reply.pitch_change_deg)
            if result is not None:
                image = result.image
                report = reported(result, report)
            reply = self._client.next_move(
                self._frame(image),
                session_id=reply.session_id,
                moved_deg=report.moved_deg,
                moved_pitch_deg=report.moved_pitch_deg,
                moved=not report.could_not_move,
            )
        else:
            raise RuntimeError(f"session {reply.session_id} not done after {_MAX_FRAMES} frames")
        correct = self._is(reply.identity.person_id if reply.identity else None, query.identity)
        # The session's most likely person, named or not (listed first among its candidates).
        nearest = reply.candidates[0] if reply.candidates else None
        return Outcome(
            start_yaw=query.yaw_deg,
            detected=detected,
            correct=correct,
            correct_closed=self._is(nearest.person_id if nearest else None, query.identity),
            moves=reply.step,
            path_yaws=tuple(img.yaw_deg for img in robot.history),
            reason=reply.reason,
            enrolled=query.identity in self._enrolled_identities,
            named=reply.identity is not None,
            path_tilts=tuple(img.tilt_deg for img in robot.history),
        )


def run_remote(
    dataset: Dataset,
    splits: Sequence[Split],
    config: EvalConfig,
    *,
    url: str,
    api_key: str | None = None,
    client_factory: Callable[[], ActiveFaceClient] | None = None,
) -> tuple[ProtocolResult, ...]:
    """Evaluate ``splits`` against the service at ``url``; ``client_factory`` overrides the client
    (tests pass one driving the app in-process)."""
    check_url(url)
    make = client_factory or (lambda: ActiveFaceClient(url, api_key=api_key))
    results = []
    with make() as client:
        try:
            client.health()
        except Exception as exc:  # any failure here means "cannot evaluate against this URL"
            raise RemoteUnavailableError(f"cannot reach the service at {url}: {exc}") from exc
        for split in splits:
            backend = RemoteBackend(client=client, dataset=dataset, split=split, theta=config.theta)
            try:
                result = evaluate_backend(dataset, split, backend, config)
            finally:
                backend.close()
            notes = (
                *result.notes,
                *backend.notes,
                "over HTTP: random sessions are seeded by the server",
            )
            results.append(replace(result, notes=notes))
    return tuple(results)
