"""Multi-view face datasets described by a ``manifest.csv``, looked up by name.

A dataset is a folder ``<root>/<name>/`` holding a ``manifest.csv`` with the columns

* ``path`` — image file, relative to the folder (or absolute),
* ``identity`` — person label,
* ``pan_deg``, ``tilt_deg`` — the dataset's own pose labels,
* ``series`` (optional) — session/recording the image belongs to ("" when absent),
* ``nose_points_to`` — ``image_left`` / ``image_right`` / ``frontal``.

Datasets disagree on the sign of pan (Pointing'04: pan < 0 means the nose points to the image's
right; QMUL the opposite), so the sign is never assumed: each row's ``yaw_deg`` in ActiveFace's
convention (yaw > 0 = nose towards the image's right, see :mod:`service.vision.types`) is ``|pan|``
signed by ``nose_points_to``, and every row must imply the same pan sign, or loading fails. A
manifest without ``nose_points_to`` must be given ``pan_sign`` explicitly. Other columns are kept
verbatim in :attr:`DatasetImage.extra` (e.g. Pointing'04's face boxes).

The root is ``$ACTIVEFACE_DATASETS``, else ``../shared/datasets`` relative to the repository root.

Usage::

    ds = load_dataset("pointing04")
    img = ds.lookup("person01", "1", tilt_deg=0, yaw_deg=30)      # nose 30° to the image's right
    ds.neighbour(img, -15).yaw_deg                                 # 15.0
    ds.tilt_neighbour(img, +20).tilt_deg                           # 30.0: the next recorded tilt up
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

__all__ = [
    "DATASETS_ENV",
    "Dataset",
    "DatasetImage",
    "ManifestError",
    "dataset_root",
    "load_dataset",
    "load_manifest",
]

DATASETS_ENV = "ACTIVEFACE_DATASETS"
_REQUIRED = ("path", "identity", "pan_deg", "tilt_deg")
_NOSE_VALUES = ("image_left", "image_right", "frontal")
# Labels are whole degrees in practice; keys are rounded so 15 and 15.0000001 are the same pose.
_KEY_DECIMALS = 3
_FRONTAL_PAN_DEG = 1e-6


class ManifestError(ValueError):
    """A manifest is malformed or inconsistent (message names the file and line)."""


def _key(value: float) -> float:
    return round(value, _KEY_DECIMALS) + 0.0


@dataclass(frozen=True, slots=True)
class DatasetImage:
    """One manifest row. ``yaw_deg`` is in ActiveFace's convention (> 0: nose to the image's right);
    ``pan_deg`` is the dataset's own label, kept for reference only.

    Usage: ``cv2.imread(str(img.path))``; ``img.extra["face_width"]`` for a dataset's own columns.
    """

    path: Path
    identity: str
    series: str
    pan_deg: float
    tilt_deg: float
    yaw_deg: float
    nose_points_to: str
    extra: Mapping[str, str] = field(default_factory=dict, compare=False, hash=False)


class Dataset:
    """An indexed manifest: a grid ``(identity, series, tilt, yaw) → image``.

    Parameters:
        name: the dataset's name (its folder name when loaded with :func:`load_dataset`).
        root: folder the relative paths were resolved against.
        images: the rows; ``(identity, series, tilt, yaw)`` must be unique.
        pan_sign: +1 when ``yaw = pan``, -1 when ``yaw = -pan`` (None if every row is frontal).

    Usage::

        ds = load_manifest("/data/pointing04/manifest.csv")
        ds.yaw_grid()                                   # (-90.0, -75.0, ..., 90.0)
        img = ds.lookup("person03", "2", tilt_deg=0, yaw_deg=-45)
        ds.neighbour(img, +15)                          # same person/series/tilt at yaw -30
    """

    def __init__(
        self, *, name: str, root: Path, images: Sequence[DatasetImage], pan_sign: int | None
    ) -> None:
        self._name = name
        self._root = root
        self._images = tuple(images)
        self._pan_sign = pan_sign
        grid: dict[tuple[str, str, float], dict[float, DatasetImage]] = {}
        for img in self._images:
            row = grid.setdefault((img.identity, img.series, _key(img.tilt_deg)), {})
            yaw = _key(img.yaw_deg)
            if yaw in row:
                raise ManifestError(
                    f"{name}: two images at identity={img.identity!r} series={img.series!r} "
                    f"tilt={img.tilt_deg} yaw={img.yaw_deg}: {row[yaw].path.name} and {img.path.name}"
                )
            row[yaw] = img
        self._grid = {k: dict(sorted(v.items())) for k, v in grid.items()}
        spacings = [b - a for a, b in zip(self.yaw_grid(), self.yaw_grid()[1:], strict=False)]
        self._yaw_step = min(spacings) if spacings else None

    @property
    def name(self) -> str:
        return self._name

    @property
    def root(self) -> Path:
        return self._root

    @property
    def images(self) -> tuple[DatasetImage, ...]:
        return self._images

    @property
    def pan_sign(self) -> int | None:
        return self._pan_sign

    @property
    def yaw_step(self) -> float | None:
        """Smallest spacing of the yaw grid (None with fewer than two yaws)."""
        return self._yaw_step

    def __len__(self) -> int:
        return len(self._images)

    def __iter__(self) -> Iterator[DatasetImage]:
        return iter(self._images)

    def __repr__(self) -> str:
        return f"Dataset(name={self._name!r}, images={len(self._images)}, pan_sign={self._pan_sign})"

    def identities(self) -> tuple[str, ...]:
        return tuple(sorted({img.identity for img in self._images}))

    def series(self, identity: str) -> tuple[str, ...]:
        return tuple(sorted({img.series for img in self._images if img.identity == identity}))

    def tilts(self) -> tuple[float, ...]:
        return tuple(sorted({_key(img.tilt_deg) for img in self._images}))

    def yaw_grid(
        self, identity: str | None = None, series: str | None = None, tilt_deg: float | None = None
    ) -> tuple[float, ...]:
        """Sorted distinct yaws, optionally of one identity / series / tilt."""
        return tuple(
            sorted(
                {
                    yaw
                    for (ident, ser, tilt), row in self._grid.items()
                    if (identity is None or ident == identity)
                    and (series is None or ser == series)
                    and (tilt_deg is None or tilt == _key(tilt_deg))
                    for yaw in row
                }
            )
        )

    def lookup(self, identity: str, series: str, *, tilt_deg: float, yaw_deg: float) -> DatasetImage | None:
        """The image at exactly this pose (to 1/1000 degree), or None."""
        return self._grid.get((identity, series, _key(tilt_deg)), {}).get(_key(yaw_deg))

    def nearest(
        self, identity: str, series: str, *, tilt_deg: float, yaw_deg: float, tolerance_deg: float
    ) -> DatasetImage | None:
        """The image whose yaw is nearest ``yaw_deg`` (same identity/series/tilt) if within tolerance.

        Equidistant yaws resolve to the one with the smaller absolute yaw (the more frontal view).
        """
        row = self._grid.get((identity, series, _key(tilt_deg)), {})
        if not row:
            return None
        yaw = min(row, key=lambda y: (abs(y - yaw_deg), abs(y)))
        return row[yaw] if abs(yaw - yaw_deg) <= tolerance_deg + 1e-9 else None

    def neighbour(
        self, image: DatasetImage, delta_deg: float, *, tolerance_deg: float = 0.0
    ) -> DatasetImage | None:
        """The image of the same identity/series/tilt at ``image.yaw_deg + delta_deg`` (or None)."""
        return self.nearest(
            image.identity,
            image.series,
            tilt_deg=image.tilt_deg,
            yaw_deg=image.yaw_deg + delta_deg,
            tolerance_deg=tolerance_deg,
        )

    def tilt_neighbour(self, image: DatasetImage, delta_deg: float) -> DatasetImage | None:
        """The image of the same identity/series/yaw at the recorded tilt nearest ``image.tilt_deg +
        delta_deg`` among those strictly on that side of ``image`` (None when there is none, or
        ``delta_deg`` is 0). Tilt grids are irregular (Pointing'04: 0, ±15, ±30, ±60, and ±90 only
        at pan 0), so there is no tolerance: any move goes to the next recorded view that way at
        least; equidistant tilts resolve to the smaller move.
        """
        if delta_deg == 0:
            return None
        here, target, sign = _key(image.tilt_deg), image.tilt_deg + delta_deg, 1 if delta_deg > 0 else -1
        yaw = _key(image.yaw_deg)
        options = [
            tilt
            for (ident, ser, tilt), row in self._grid.items()
            if ident == image.identity and ser == image.series and yaw in row and (tilt - here) * sign > 0
        ]
        if not options:
            return None
        tilt = min(options, key=lambda t: (abs(t - target), abs(t - here)))
        return self._grid[(image.identity, image.series, tilt)][yaw]


def dataset_root(env: Mapping[str, str] | None = None) -> Path:
    """``$ACTIVEFACE_DATASETS`` if set, else ``<repo root>/../shared/datasets``.

    ``env`` defaults to ``os.environ``; read at call time, so tests can pass their own mapping.
    """
    environ = os.environ if env is None else env
    value = environ.get(DATASETS_ENV)
    if value:
        return Path(value).expanduser()
    return Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


def load_dataset(name: str, *, root: Path | None = None) -> Dataset:
    """Load ``<root>/<name>/manifest.csv`` (root: :func:`dataset_root`).

    Raises ValueError for a name that is not a plain folder name, FileNotFoundError when absent.
    """
    if not name or name in (".", "..") or "/" in name or "\\" in name:
        raise ValueError(f"dataset name must be a plain folder name, got {name!r}")
    base = dataset_root() if root is None else root
    manifest = base / name / "manifest.csv"
    if not manifest.is_file():
        available = sorted(p.parent.name for p in base.glob("*/manifest.csv")) if base.is_dir() else []
        raise FileNotFoundError(
            f"no dataset {name!r}: {manifest} does not exist (available under {base}: {available or 'none'}; "
            f"set {DATASETS_ENV} to another root)"
        )
    return load_manifest(manifest, name=name)


def load_manifest(path: Path | str, *, name: str | None = None, pan_sign: int | None = None) -> Dataset:
    """Read a manifest and derive every row's ``yaw_deg``.

    Parameters:
        path: the ``manifest.csv``; relative image paths are resolved against its folder.
        name: dataset name (default: the folder's name).
        pan_sign: +1 if ``yaw = pan`` in this dataset, -1 if ``yaw = -pan``. Required when the
            manifest has no ``nose_points_to`` column; otherwise it is checked against it.

    Raises :class:`ManifestError` for missing columns, bad values, rows that disagree on the pan sign
    (or with ``pan_sign``), and duplicate poses.
    """
    manifest = Path(path)
    if pan_sign not in (None, 1, -1):
        raise ValueError(f"pan_sign must be +1, -1 or None, got {pan_sign!r}")
    folder = manifest.parent
    with manifest.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        columns = tuple(reader.fieldnames or ())
        missing = [c for c in _REQUIRED if c not in columns]
        if missing:
            raise ManifestError(f"{manifest}: missing column(s) {', '.join(missing)}")
        has_nose = "nose_points_to" in columns
        if not has_nose and pan_sign is None:
            raise ManifestError(
                f"{manifest}: no nose_points_to column; pass pan_sign=+1 (yaw = pan) or -1 (yaw = -pan) "
                "after checking the images: the pan sign differs between datasets"
            )
        known = {*_REQUIRED, "series", "nose_points_to"}
        rows = list(enumerate(reader, start=2))

    images: list[DatasetImage] = []
    # First row that fixed the sign, to name both rows when another disagrees.
    sign_from: tuple[int, int] | None = None if pan_sign is None else (pan_sign, 0)
    for line, row in rows:
        where = f"{manifest}:{line}"
        try:
            pan = float(row["pan_deg"])
            tilt = float(row["tilt_deg"])
        except (TypeError, ValueError):
            raise ManifestError(f"{where}: pan_deg/tilt_deg must be numbers") from None
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            raise ManifestError(f"{where}: pan_deg/tilt_deg must be finite")
        if not row["path"] or not row["identity"]:
            raise ManifestError(f"{where}: path and identity must not be empty")
        if has_nose:
            nose = (row["nose_points_to"] or "").strip()
            if nose not in _NOSE_VALUES:
                raise ManifestError(f"{where}: nose_points_to must be one of {_NOSE_VALUES}, got {nose!r}")
        else:
            # No column: the caller vouched for the sign (pan_sign is set, checked above).
            yaw_guess = pan if pan_sign == 1 else -pan
            nose = (
                "frontal" if abs(pan) < _FRONTAL_PAN_DEG else "image_right" if yaw_guess > 0 else "image_left"
            )
        if nose == "frontal":
            if abs(pan) >= _FRONTAL_PAN_DEG:
                raise ManifestError(f"{where}: nose_points_to is frontal but pan_deg is {pan}")
            yaw = 0.0
        else:
            if abs(pan) < _FRONTAL_PAN_DEG:
                raise ManifestError(f"{where}: pan_deg is 0 but nose_points_to is {nose}")
            yaw = abs(pan) if nose == "image_right" else -abs(pan)
            row_sign = 1 if (yaw > 0) == (pan > 0) else -1
            if sign_from is None:
                sign_from = (row_sign, line)
            elif row_sign != sign_from[0]:
                origin = "pan_sign argument" if sign_from[1] == 0 else f"line {sign_from[1]}"
                raise ManifestError(
                    f"{where}: pan {pan} with nose to the {nose.removeprefix('image_')} implies yaw = "
                    f"{'+' if row_sign > 0 else '-'}pan, but {origin} implies the opposite sign"
                )
        image_path = Path(row["path"])
        images.append(
            DatasetImage(
                path=image_path if image_path.is_absolute() else folder / image_path,
                identity=row["identity"],
                series=(row.get("series") or "").strip(),
                pan_deg=pan,
                tilt_deg=tilt,
                yaw_deg=yaw,
                nose_points_to=nose,
                extra=MappingProxyType(
                    {k: v or "" for k, v in row.items() if k is not None and k not in known}
                ),
            )
        )
    return Dataset(
        name=name or folder.name,
        root=folder,
        images=images,
        pan_sign=None if sign_from is None else sign_from[0],
    )
