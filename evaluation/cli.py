"""``activeface eval``: run the policies on a multi-view dataset and write the report.

    activeface eval [--dataset pointing04 | --manifest PATH] [--protocol a --protocol b ...]
                    [--out out/eval] [--cache-dir out/cache] [--theta 15] [--steps 1,2,4]
                    [--threshold 1.128] [--threads 2] [--limit Q] [--policies a,b]
                    [--no-variants] [--two-axis] [--url URL --api-key KEY] [--quiet]

The markdown report is printed to stdout; ``report.json``, ``report.md`` and the PNG plots go to
``--out``. Per-image vision results are cached under ``--cache-dir`` (keyed by models, settings and
vision code), so a second run only replays the episodes.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from evaluation.analysis import Synthesizer
    from evaluation.protocols import Split
    from evaluation.report import Evaluation
    from evaluation.specs import EvalConfig
    from service.vision.pipeline import VisionPipeline

from evaluation.datasets import Dataset, load_dataset, load_manifest
from evaluation.protocols import DEFAULT_STEPS, PROTOCOLS, select
from service.active import DEFAULT_THETA, policy_names

__all__ = ["add_eval_arguments", "main", "run_eval"]

logger = logging.getLogger(__name__)


def _steps(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--steps takes comma-separated integers, got {text!r}") from None
    if not values or any(v < 1 or v > 8 for v in values):
        raise argparse.ArgumentTypeError(f"--steps values must be in 1..8, got {text!r}")
    return values


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in policy_names()]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown policies {unknown}; known: {', '.join(policy_names())}")
    return names


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``eval`` options to ``parser``."""
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--dataset", default="pointing04", help="dataset folder name under $ACTIVEFACE_DATASETS"
    )
    source.add_argument("--manifest", type=Path, help="a manifest.csv to evaluate instead of --dataset")
    parser.add_argument(
        "--protocol",
        action="append",
        choices=sorted(PROTOCOLS),
        help="protocol to run (repeatable; default: all). "
        + "; ".join(f"{p.key}: {p.title}" for p in PROTOCOLS.values()),
    )
    parser.add_argument("--out", type=Path, default=Path("out/eval"), help="report folder (default out/eval)")
    parser.add_argument("--cache-dir", type=Path, default=Path("out/cache"), help="analysis cache folder")
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the analysis cache")
    parser.add_argument(
        "--theta",
        type=float,
        default=None,
        help="step θ in degrees (default: the dataset's yaw grid step, 15 on Pointing'04)",
    )
    parser.add_argument("--steps", type=_steps, default=DEFAULT_STEPS, help="N values, e.g. 1,2,4 (default)")
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="recognition threshold (default: ACTIVEFACE_RECOGNITION_THRESHOLD or 1.128)",
    )
    parser.add_argument("--threads", type=int, default=2, help="precompute worker threads (default 2)")
    parser.add_argument(
        "--limit", type=int, default=None, help="at most this many queries per protocol (dev runs)"
    )
    parser.add_argument(
        "--policies", type=_names, default=None, help="comma-separated policies (default: all)"
    )
    parser.add_argument("--no-variants", action="store_true", help="skip the synthesis option sweep")
    parser.add_argument(
        "--two-axis",
        action="store_true",
        help="also run every moving policy as a robot that moves in pitch too (axes=yaw,pitch; labelled "
        "'<policy> +pitch'); the pitch step is ACTIVEFACE_PITCH_THETA_DEG",
    )
    parser.add_argument(
        "--tradeoff",
        default=None,
        help="comma-separated unknown_below values at which every moving policy is also run "
        "(accuracy-vs-moves curves), e.g. 0,0.02,0.05,0.1,0.2",
    )
    parser.add_argument(
        "--degradation",
        action="append",
        default=None,
        help="also run every protocol with the query frames degraded (repeatable, or 'all'): "
        "clean, grey, tight_crop, low_res, blur, jpeg30, gamma, noise, roll, grey_tight; the gallery stays "
        "clean",
    )
    parser.add_argument("--url", default=None, help="run the episodes through a running service's HTTP API")
    parser.add_argument("--api-key", default=None, help="API key for --url")
    parser.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def _load(args: argparse.Namespace) -> Dataset:
    if args.manifest is not None:
        return load_manifest(args.manifest)
    return load_dataset(args.dataset)


def main(argv: Sequence[str] | None = None) -> int:
    """``activeface eval [options]``: parse ``argv`` (default: the process's) and run the evaluation."""
    parser = argparse.ArgumentParser(
        prog="activeface eval", description="evaluate recognition policies on a manifest.csv dataset"
    )
    add_eval_arguments(parser)
    return run_eval(parser.parse_args(argv))


def run_eval(args: argparse.Namespace) -> int:
    """Run ``activeface eval``; returns the process exit code (2 for a usage or setup error)."""
    # The evaluation machinery (models, gallery, service) is imported only when eval runs, so the
    # other ``activeface`` commands start fast.
    from evaluation.remote import RemoteUnavailableError, check_url, run_remote
    from evaluation.report import Evaluation, to_markdown, write_outputs
    from evaluation.runner import limit_queries
    from evaluation.specs import DEFAULT_POLICIES, EvalConfig, synthesis_variants, two_axis_twins

    if not args.quiet:
        logging.getLogger("evaluation").setLevel(logging.INFO)
    if args.url:
        try:
            check_url(args.url)
        except RemoteUnavailableError as exc:
            print(f"activeface eval: {exc}", file=sys.stderr)
            return 2
    if args.threads < 1:
        print("activeface eval: --threads must be >= 1", file=sys.stderr)
        return 2
    started = time.perf_counter()
    try:
        dataset = _load(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"activeface eval: {exc}", file=sys.stderr)
        return 2

    from service.config import get_settings

    settings = get_settings()
    threshold = args.threshold if args.threshold is not None else settings.recognition_threshold
    theta = args.theta if args.theta is not None else (dataset.yaw_step or DEFAULT_THETA)
    specs = (
        DEFAULT_POLICIES
        if args.policies is None
        else tuple(s for s in DEFAULT_POLICIES if s.name in args.policies)
    )
    if args.two_axis:
        specs = two_axis_twins(specs)
    try:
        config = EvalConfig(
            theta=theta,
            threshold=threshold,
            steps=args.steps,
            settings=settings,
            tradeoff=tuple(float(v) for v in args.tradeoff.split(",") if v.strip()) if args.tradeoff else (),
            threads=args.threads,
            policies=specs,
            variants=() if args.no_variants else synthesis_variants(),
        )
        splits = [limit_queries(split, args.limit) for split in _splits(dataset, args.protocol)]
    except ValueError as exc:
        print(f"activeface eval: {exc}", file=sys.stderr)
        return 2

    degradations = _degradation_names(args.degradation)
    if degradations is None:
        print("activeface eval: unknown --degradation (see --help)", file=sys.stderr)
        return 2
    if args.url and degradations:
        print("activeface eval: --degradation runs in-process only", file=sys.stderr)
        return 2
    if args.url:
        try:
            results = run_remote(dataset, splits, config, url=args.url, api_key=args.api_key)
        except RemoteUnavailableError as exc:
            print(f"activeface eval: {exc}", file=sys.stderr)
            return 2
        evaluation = Evaluation(
            dataset=dataset.name,
            config=config,
            results=results,
            seconds=time.perf_counter() - started,
            mode=f"over HTTP ({args.url})",
        )
    else:
        evaluation = _in_process(args, dataset, splits, config, started, degradations)
    paths = write_outputs(evaluation, args.out)
    print(to_markdown(evaluation))
    print("wrote " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0


def _splits(dataset: Dataset, asked: list[str] | None) -> list[Split]:
    """The protocols asked for, or by default every protocol this dataset has queries for (e.g. a
    manifest without tilted views has none for (g)/(h), which are then skipped and said so).
    ValueError when an asked protocol, or every protocol, selects nothing."""
    if asked:
        return [select(PROTOCOLS[k], dataset) for k in dict.fromkeys(asked)]
    splits = []
    for key in sorted(PROTOCOLS):
        try:
            splits.append(select(PROTOCOLS[key], dataset))
        except ValueError as exc:
            logger.warning("skipping protocol %s: %s", key, exc)
    if not splits:
        raise ValueError(f"no protocol selects a gallery and queries in dataset {dataset.name!r}")
    return splits


def _degradation_names(values: list[str] | None) -> tuple[str, ...] | None:
    """The degradations asked for (without ``clean``, which is the main run); None if one is unknown."""
    from evaluation.degradations import DEGRADATIONS

    names: list[str] = []
    for value in values or []:
        names += list(DEGRADATIONS) if value == "all" else [v.strip() for v in value.split(",") if v.strip()]
    if any(n not in DEGRADATIONS for n in names):
        return None
    return tuple(n for n in dict.fromkeys(names) if n != "clean")


def _in_process(
    args: argparse.Namespace,
    dataset: Dataset,
    splits: list[Split],
    config: EvalConfig,
    started: float,
    degradations: tuple[str, ...] = (),
) -> Evaluation:
    from evaluation.analysis import AnalysisCache
    from evaluation.report import Evaluation
    from evaluation.runner import ProtocolResult, evaluate_split, prepare
    from service.config import get_settings
    from service.core import build_pipeline

    # One onnxruntime thread per session: the pool's workers supply the parallelism.
    pipeline = build_pipeline(get_settings().model_copy(update={"threads": 1}))
    synthesizer = _synthesizer(pipeline)

    def caches_for(degradation: str) -> dict[float, AnalysisCache]:
        out: dict[float, AnalysisCache] = {}
        for scale in sorted({s.protocol.query_scale for s in splits} | {1.0}):
            name = AnalysisCache.cache_name(
                dataset=dataset.name,
                pipeline=pipeline,
                scale=scale,
                synthesizer=synthesizer is not None,
                degradation=degradation,
            )
            out[scale] = AnalysisCache(
                pipeline=pipeline,
                synthesizer=synthesizer,
                cache_file=None if args.no_cache else args.cache_dir / name,
                scale=scale,
                root=dataset.root,
                degradation=degradation,
            )
        return out

    caches = caches_for("clean")
    setup = time.perf_counter() - started

    t0 = time.perf_counter()
    prepare(dataset, splits, caches, config)
    precompute = time.perf_counter() - t0
    t1 = time.perf_counter()
    results = tuple(evaluate_split(dataset, s, caches, config) for s in splits)
    robustness: dict[str, tuple[ProtocolResult, ...]] = {}
    for degradation in degradations:
        degraded = caches_for(degradation)
        prepare(dataset, splits, degraded, config, gallery_cache=caches[1.0])
        robustness[degradation] = tuple(
            evaluate_split(dataset, s, degraded, config, gallery_cache=caches[1.0]) for s in splits
        )
        for cache in degraded.values():
            cache.save()
    episodes = time.perf_counter() - t1
    for cache in caches.values():
        cache.save()  # records computed lazily during the episodes, if any
    logger.info(
        "%d analysis jobs run; %d real frames held in %d cache file(s)",
        sum(c.computed for c in caches.values()),
        sum(len(c) for c in caches.values()),
        len(caches),
    )
    return Evaluation(
        dataset=dataset.name,
        config=config,
        results=results,
        seconds=time.perf_counter() - started,
        timings={"setup": setup, "precompute": precompute, "episodes": episodes},
        robustness=robustness,
    )


def _synthesizer(pipeline: VisionPipeline) -> Synthesizer | None:
    """The service's view synthesizer, built as ``service.core.build_core`` builds it (sharing the
    pipeline's pose estimator); None — every synthesized view refused — if it cannot be imported."""
    try:
        from service.vision.synthesis import ViewSynthesizer
    except ImportError as exc:
        logger.warning("view synthesis unavailable (%s): every synthesized view counts as refused", exc)
        return None
    from service.vision.pose import HeadPoseEstimator

    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    synthesizer: Synthesizer = ViewSynthesizer(pose_estimator=pose)
    return synthesizer
