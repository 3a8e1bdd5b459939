"""The one typed settings object. Environment variables use the ``ACTIVEFACE_`` prefix.

Defaults run embedded: models converted into ``<data_dir>/models``, the gallery in SQLite under
``<data_dir>``, sessions in memory, no external servers. Build it with :func:`get_settings` (reads the
environment) or ``Settings(...)`` directly in tests; there is no module-level instance.
"""

from __future__ import annotations

import hashlib
import ipaddress
from pathlib import Path
from typing import Any, Literal

import pydantic_settings
from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.recognition import SFACE_L2_THRESHOLD
from gallery.index_config import DEFAULT_APPROXIMATE_FROM, IndexConfig
from service.active.config import DEFAULT_PITCH_THETA, MAX_STEP_DEG, MIN_STEP_DEG
from service.active.liveness import DEFAULT_LIVENESS_MOVE_DEG, DEFAULT_LIVENESS_THRESHOLD, MIN_MOVE_DEG
from service.vision.types import DetectorView

__all__ = ["Settings", "SettingsError", "get_settings"]

_ENV_PREFIX = "ACTIVEFACE_"


class Settings(BaseSettings):
    """Service configuration; every field can be set as ``ACTIVEFACE_<FIELD>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix=_ENV_PREFIX, extra="ignore")

    # production refuses unsafe combinations (e.g. an in-memory gallery).
    environment: Literal["development", "production"] = "development"
    # Bind address; anything but loopback requires API keys.
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=1, le=65535)  # `make serve PORT=9000` / `python -m service --port 9000`

    data_dir: Path = Path(".activeface")  # SQLite gallery and converted models live here by default
    # Where converted models are cached; defaults to <data_dir>/models.
    model_cache_dir: Path | None = None
    # Replacement ONNX files following the documented detector / embedder contracts
    # (service.vision.detector, service.vision.embedder). None = the shipped YuNet / SFace.
    detector_path: Path | None = None
    embedder_path: Path | None = None
    threads: int = Field(0, ge=0, le=64, description="onnxruntime intra-op threads; 0 = one per core")
    # Embedder arithmetic (issue 21): fp32, or int8 (static quantization calibrated on aligned Pointing'04
    # series-1 and LFW crops; speed and cosine to fp32 in docs/results/performance.md). int8 embeddings
    # carry their own fingerprint, so a gallery enrolled at the other precision is re-embedded, not mixed.
    # fp32 stays the default: the confidence model is fitted on fp32 distances.
    precision: Literal["fp32", "int8"] = "fp32"
    # Faces of concurrent requests share embedder passes (service.vision.batching); false = one per call.
    # Off by default: on this 2-core AVX2 machine kind it showed no throughput gain at 16 or 64 robots
    # (0.61-1.24x, docs/results/performance.md), and a lone robot gains nothing either.
    embed_batching: bool = False
    # A pass waits this long for more faces, only while another pass runs (a lone robot never waits).
    embed_batch_wait_ms: float = Field(2.0, ge=0.0, le=2.0)
    # Faces waiting for the embedder at most; more wait up to decode_wait_s for room, then 503 overloaded.
    embed_queue_faces: int = Field(256, ge=1, le=65536)

    # Gallery storage URL; None = SQLite file <data_dir>/gallery.db.
    gallery_url: str | None = None
    # faiss OpenMP threads per search (1 is fastest for request-sized searches; 0 = faiss default).
    search_threads: int = Field(1, ge=0, le=64)
    # Keep the uploaded enrollment bytes so the gallery can be re-embedded by a new model.
    store_face_images: bool = True

    # Detector operating point (issue 9), chosen by `bench/detector.py` from recall on Pointing'04 series 1
    # and its degraded copies and false positives on face-free images: faces scoring >= the score
    # threshold, or, in a frame where none does, those scoring >= the fallback (a second, lower pass).
    # A fallback above the score threshold means one pass (so lowering only the first knob still works).
    detector_score_threshold: float = Field(0.75, ge=0.0, le=1.0)
    detector_fallback_threshold: float = Field(0.55, ge=0.0, le=1.0)
    # Hard views (issue 19): in a frame where no face reaches the fallback, the detector also runs the frame
    # mirrored, padded and upscaled, and returns the faces whose score averaged over the plain frame and
    # these views reaches the fallback (profiles, tight crops and small faces it missed; a face-like
    # texture rarely fires in every view). Chosen by `bench/detector.py --hard-views` on series 1: the
    # most heads found with no more face-free detections. A JSON list in the environment; '[]' = off.
    detector_extra_views: tuple[DetectorView, ...] = ("mirror", "pad", "upscale")
    detector_max_side: int = Field(
        640, ge=64, le=4096
    )  # frames are downscaled to this longest side to detect
    min_face_size: int = Field(16, ge=1)  # smaller faces (pixels) are ignored
    max_faces: int = Field(16, ge=1, le=256)  # at most this many faces per frame (largest first)

    # Verification threshold on L2 distance between unit embeddings (FRC = 1 - d / threshold).
    recognition_threshold: float = Field(SFACE_L2_THRESHOLD, gt=0.0, le=2.0)

    # Request limits: bad input is refused with 4xx before it can exhaust memory.
    max_upload_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_image_pixels: int = Field(40_000_000, ge=64 * 64)

    # Open-set decisions (issue 9): calibrated confidence, operating point, session fusion and stop rule.
    # The confidence model asset; None = the shipped service/calibration/assets/confidence.json.
    confidence_model_path: Path | None = None
    # The share of strangers the service accepts to name; the ONE knob behind the operating point.
    target_far: float = Field(0.01, gt=0.0, lt=1.0)
    # How a session pools its views (service.active.fusion) and when it stops (PolicyConfig.stop).
    fusion: Literal["max", "mean_distance", "sum_similarity", "evidence"] = "evidence"
    stop: Literal["paper", "settled"] = "settled"
    # stop="settled": give up as "unknown" once the best person's likelihood ratio against "someone else" is
    # below this (0.02: 50 to 1 against; the move-cost knob). A ratio, not a posterior: see PolicyConfig.
    unknown_below: float = Field(0.02, ge=0.0, le=1.0)
    # Corrections (issue 22, "that's not X"): a face whose cosine similarity to a corrected face of X is at
    # least this is never named X (X leaves its candidates; the posterior renormalises over the others and
    # nobody). 0.5, chosen by bench/feedback.py on LFW's "fit" half: the smallest radius whose refusals of
    # X's own photos stay within 1 %; on the other half no corrected name came back at the default FAR
    # (docs/results/feedback.md). Lower covers more of the stranger's photos and refuses more of X's.
    correction_radius: float = Field(0.5, ge=-1.0, le=1.0)

    # Liveness from the robot's moves (issue 22, service.active.liveness). "required": a session names
    # someone only once its moves have shown a 3D head (it asks one move of liveness_move_deg when it would
    # otherwise name first); "optional": answers only report it. A session's first frame may set it.
    liveness: Literal["optional", "required"] = "optional"
    # The liveness operating point (score >= it: live), fitted on Pointing'04 series 1 sessions and
    # rendered attacks at BPCER 1 % (bench/liveness.py --fit; docs/results/liveness.md).
    liveness_threshold: float = Field(DEFAULT_LIVENESS_THRESHOLD, ge=0.0, le=1.0)
    # The move (observed-yaw degrees) liveness=required asks before naming; at least 25, the smallest that
    # decides (a smaller yaw change leaves the liveness undecided).
    liveness_move_deg: float = Field(DEFAULT_LIVENESS_MOVE_DEG, ge=MIN_MOVE_DEG, le=MAX_STEP_DEG)

    # Active policy defaults (overridable per session).
    theta_deg: float = Field(15.0, ge=MIN_STEP_DEG, le=MAX_STEP_DEG)
    max_steps: int = Field(2, ge=0, le=8)
    threshold_t: float = Field(0.5, ge=0.0, le=1.0)
    # Pitch step of a session whose robot declares axes=yaw,pitch (chosen on Pointing'04 series 1).
    pitch_theta_deg: float = Field(DEFAULT_PITCH_THETA, ge=MIN_STEP_DEG, le=MAX_STEP_DEG)
    # Measured best on every protocol (README, `activeface eval`); "synthesis" is the paper's policy.
    policy: str = "pose-steps"
    session_ttl_s: float = Field(300.0, gt=0.0)  # a session idle this long expires (404 session_expired)
    # None = in-process sessions; redis://host:port/db to share sessions between replicas.
    sessions_url: str | None = None
    sessions_key_prefix: str = "activeface:session:"  # Redis key prefix of sessions
    # How often a replica polls the shared (PostgreSQL) gallery's change sequence besides LISTEN/NOTIFY.
    gallery_sync_poll_s: float = Field(0.5, gt=0.0, le=10.0)

    # API keys as "key_id:role:salt_hex:hmac_hex" lines (see service.auth; `activeface hash-key`).
    # Env: ACTIVEFACE_API_KEYS as a JSON list. Empty = open, allowed only on a loopback bind.
    api_keys: list[str] = Field(default_factory=list)
    api_keys_file: Path | None = None
    # Per-key token bucket; 0 disables the limit.
    rate_limit_per_s: float = Field(0.0, ge=0.0)
    rate_limit_burst: int = Field(20, ge=1)
    # Fleet-wide rate limit (issue 13): with sessions_url in Redis the buckets live there too, one budget
    # per key across every replica; this prefix names them.
    rate_limit_key_prefix: str = "activeface:ratelimit:"
    # The fleet-wide limit waits at most this long for Redis per request (a script answers in < 1 ms).
    rate_limit_redis_timeout_s: float = Field(0.1, gt=0.0, le=10.0)
    # After a Redis failure the limit is kept by a bucket in this process (same rate and burst), and Redis
    # is asked again only after this long: a stalled Redis delays one request per interval, not every one.
    rate_limit_redis_retry_s: float = Field(5.0, gt=0.0, le=300.0)

    # --- Gallery scale (issue 13): index kind, saved index snapshot, serving while the gallery loads ---
    # "auto" = exact search below index_approximate_from faces, HNSW from there; or force one kind.
    index_kind: Literal["auto", "exact", "hnsw"] = "auto"
    index_approximate_from: int = Field(DEFAULT_APPROXIMATE_FROM, ge=1)
    # HNSW candidate list per search: larger finds the true nearest face more often, slower.
    index_ef_search: int = Field(64, ge=1, le=4096)
    # Save the built index here and load it at the next start (seconds instead of a rebuild);
    # None = <data_dir>/index; index_snapshot=false disables it.
    index_snapshot: bool = True
    index_snapshot_dir: Path | None = None
    # Accept connections while the gallery loads (/readyz answers 503 "loading n / N" meanwhile) instead
    # of starting to listen only once it is loaded.
    serve_while_loading: bool = False

    # --- pose-augmented enrollment (issue 10) ---------------------------------------------------------
    # Each enrolled image is also rendered at these yaw changes (degrees; and at these pitch changes with
    # yaw unchanged) and the views' embeddings are stored as synthetic samples of the person. Empty = off.
    # Off by default: with the calibrated confidence at its operating point, no view set raised enrolled-
    # named-right at the same strangers-named rate on Pointing'04 series 1 (bench/enrollment_views.py and
    # the eval runs in docs/results/enrollment_views.md). The best set there: yaws ±10/20/30 + pitch ±10.
    enrollment_view_yaws: list[float] = Field(default_factory=list)
    enrollment_view_pitches: list[float] = Field(default_factory=list)
    # Fill surface the source hid with its mirror image when rendering enrollment views.
    enrollment_view_symmetry: bool = False
    # Enrollment images whose |yaw| is at least this are enrolled without synthetic samples.
    enrollment_view_max_source_yaw: float = Field(75.0, gt=0.0, le=90.0)
    # A match on a synthetic sample counts as this much further away (L2) than it measured: more samples
    # per person mean more chances to match a stranger, so a rendered view is weaker evidence than a photo.
    # 0.015 is the smallest penalty that kept strangers named at the unaugmented rate on series-1
    # queries with the current confidence model (docs/results/enrollment_views.md §2b).
    enrollment_view_penalty: float = Field(0.015, ge=0.0, le=1.0)

    # --- enrolment quality bar (issue 23) ---------------------------------------------------------------
    # Enrolment refuses a face beyond |yaw| 60° (422 low_quality; force=true stores it flagged). Chosen by
    # bench/enrolment_quality.py on Pointing'04 series 1 and LFW fit identities (docs/results/
    # enrolment-quality.md): the most recognitions, strangers named not raised, among bars refusing
    # <= 5 % of ordinary ±45° photos.
    enrollment_max_abs_yaw_deg: float = Field(60.0, ge=0.0, le=90.0)
    # Further floors, measured in every report but off by default (0; pitch 90): within the same limits
    # none raised recognitions as much as the yaw bound, alone or added to it (same document).
    enrollment_min_eye_distance_px: float = Field(0.0, ge=0.0)
    enrollment_min_sharpness: float = Field(0.0, ge=0.0)
    enrollment_max_abs_pitch_deg: float = Field(90.0, ge=0.0, le=90.0)
    enrollment_min_detector_score: float = Field(0.0, ge=0.0, le=1.0)
    enrollment_min_embedding_norm: float = Field(0.0, ge=0.0)

    # glibc malloc arenas for the server process (service.__main__.limit_malloc_arenas); 0 = glibc default.
    malloc_arenas: int = Field(2, ge=0, le=64)

    # --- hostile and unlucky input (issue 14) ---
    # Every gallery call (connect, pool wait, statement; checked client-side too, since a stalled
    # server answers nothing) and every Redis command give up after this long with 503.
    gallery_timeout_s: float = Field(5.0, gt=0.0, le=300.0)
    sessions_timeout_s: float = Field(1.0, gt=0.0, le=60.0)
    # PostgreSQL, set on the server for every connection (issue 25): a write waits at most this long for a
    # lock (then 503). Every write transaction measured took <= 74 ms, even 8 writers on 2 replicas
    # contending (python -m bench.pg_write_bounds).
    gallery_lock_timeout_s: float = Field(2.0, gt=0.0, le=300.0)
    # PostgreSQL: the server ends a session idle this long inside a transaction (a replica cut off, stopped
    # or paused mid-write), releasing its locks, so a frozen replica blocks the others' writes this long.
    gallery_idle_in_transaction_s: float = Field(3.0, gt=0.0, le=3600.0)
    # PostgreSQL change sequence rows older than this are pruned (a replica away longer reloads its index).
    gallery_changes_retention_s: float = Field(86_400.0, ge=0.0)
    # /readyz answers within this budget from cached backend checks (a probe's timeout is often 1-2 s).
    readiness_budget_s: float = Field(0.5, gt=0.0, le=10.0)
    # Bodies of JSON routes (persons); frame routes are bounded by max_upload_bytes (+ base64/multipart).
    max_json_body_bytes: int = Field(256 * 1024, ge=1024)
    # A gallery archive uploaded to POST /v1/gallery/import (issue 23) is spooled to a temporary file in
    # data_dir (never held in memory: the container's root filesystem is read-only, /data is not) and
    # checked whole before anything is stored; larger bodies are refused with 413.
    max_import_bytes: int = Field(8 * 1024 * 1024 * 1024, ge=1024 * 1024)
    # Decoded pixels held at once by all requests of this replica (≈ 3 bytes/pixel); a decode that
    # would exceed it waits up to decode_wait_s, then answers 503 overloaded.
    decode_memory_budget_mb: int = Field(512, ge=16)
    decode_wait_s: float = Field(2.0, ge=0.0, le=60.0)

    # --- console and robot integration (issue 12) ---
    # Folder of `activeface eval` output whose PNG plots the console's Evaluation page shows (e.g.
    # out/eval); None = no plots.
    console_eval_dir: Path | None = None
    # The robot camera's focal length as a multiple of the image width, for head pose (yaw_change_deg):
    # 1 / (2·tan(horizontal FOV / 2)); 1.0 ≈ a 53° webcam, 0.5 ≈ 90°, 1.5 ≈ 37°.
    camera_focal_scale: float = Field(1.0, gt=0.1, le=10.0)

    log_level: str = "INFO"  # DEBUG, INFO, WARNING or ERROR
    log_json: bool = True  # JSON log lines (false: plain text)

    @field_validator("data_dir", "model_cache_dir", "index_snapshot_dir", mode="after")
    @classmethod
    def _expand(cls, value: Path | None) -> Path | None:
        return value.expanduser() if value is not None else None

    @field_validator("enrollment_view_yaws", "enrollment_view_pitches", mode="after")
    @classmethod
    def _check_view_deltas(cls, value: list[float]) -> list[float]:
        if any(not -90.0 <= d <= 90.0 or d == 0.0 for d in value):
            raise ValueError("view deltas must be non-zero degrees within [-90, 90]")
        if len(set(value)) != len(value):
            raise ValueError("view deltas must not repeat")
        return value

    @model_validator(mode="after")
    def _refuse_unsafe(self) -> Settings:
        if self.environment == "production" and self.gallery_url and self.gallery_url.startswith("memory:"):
            raise ValueError("an in-memory gallery loses every enrollment on restart; refused in production")
        if not self.binds_loopback_only and not self.key_lines():
            raise ValueError(
                f"refusing to serve on {self.host} without API keys: anyone on the network could enroll "
                "or delete people. Configure ACTIVEFACE_API_KEYS / ACTIVEFACE_API_KEYS_FILE, "
                "or bind 127.0.0.1"
            )
        return self

    def key_lines(self) -> list[str]:
        """Configured key entries from ``api_keys`` and ``api_keys_file`` (comments and blanks dropped)."""
        lines = list(self.api_keys)
        if self.api_keys_file is not None:
            lines += self.api_keys_file.read_text(encoding="utf-8").splitlines()
        return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]

    @property
    def detector_fallback(self) -> float:
        """The fallback threshold in effect: never above ``detector_score_threshold``."""
        return min(self.detector_fallback_threshold, self.detector_score_threshold)

    @property
    def models_dir(self) -> Path:
        return self.model_cache_dir or self.data_dir / "models"

    @property
    def index_config(self) -> IndexConfig:
        return IndexConfig(
            kind=self.index_kind,
            approximate_from=self.index_approximate_from,
            ef_search=self.index_ef_search,
        )

    @property
    def index_snapshot_path(self) -> Path | None:
        """This gallery's snapshot folder: named by a hash of the gallery URL, so two galleries never
        share one, and the URL (which may carry credentials) never appears in a file name."""
        if not self.index_snapshot:
            return None
        digest = hashlib.sha256(self.resolved_gallery_url.encode("utf-8")).hexdigest()[:16]
        return (self.index_snapshot_dir or self.data_dir / "index") / f"gallery-{digest}"

    @property
    def resolved_gallery_url(self) -> str:
        return self.gallery_url or f"sqlite:///{(self.data_dir / 'gallery.db').resolve()}"

    @property
    def binds_loopback_only(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False


class SettingsError(ValueError):
    """Invalid configuration: one line per problem, each naming its ``ACTIVEFACE_*`` variable."""


def get_settings(**overrides: Any) -> Settings:
    """Read settings from the environment (``ACTIVEFACE_*``), ``overrides`` (field names) winning.

    ``SettingsError`` when a value is refused: pydantic's own message names neither the variable nor
    the field ("Input should be less than 1"), which leaves an operator guessing which of a dozen
    variables to fix. Values are not repeated (one may be a key or a database password).
    """
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise SettingsError("; ".join(_problems(exc))) from None
    except pydantic_settings.SettingsError as exc:
        # A list or mapping setting that is not JSON: 'error parsing value for field "x" from source ...'.
        field = str(exc).split('"')[1] if str(exc).count('"') >= 2 else ""
        where = f"{_ENV_PREFIX}{field.upper()}" if field else "a setting"
        raise SettingsError(f"{where}: not valid JSON (a list is written [1, 2])") from None


def _problems(exc: ValidationError) -> list[str]:
    out = []
    for error in exc.errors(include_url=False, include_input=False):
        loc = error.get("loc", ())
        message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        if not loc:  # a rule over several settings: its message names the variables itself
            out.append(message)
            continue
        where = f"{_ENV_PREFIX}{str(loc[0]).upper()}"
        if len(loc) > 1:  # an item of a list setting
            where += f" (item {'.'.join(map(str, loc[1:]))})"
        out.append(f"{where}: {message}")
    return out
