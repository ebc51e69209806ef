"""`kama eval --out DIR`: the paper's ablation table on synthetic test sets, with throughput."""

from __future__ import annotations

import logging
import sys

from kama.commands import args as A
from kama.errors import InputError
from kama.eval.data import TEST_SETS
from kama.eval.noise import NOISE_LEVELS
from kama.eval.table import METHOD_KEYS, EvalConfig, run_table, save, to_markdown
from kama.io.staging import check_output_folder
from kama.mocap import cmu_clips_available
from kama.runtime import torch_threads

log = logging.getLogger(__name__)

# --quick: small enough to run inside the test suite on 2 cores (well under a minute)
QUICK = {"size": 8, "iterations": 20, "noise": "medium", "sets": "random"}
DEFAULTS = {"size": 200, "iterations": None, "noise": "low,medium,high", "sets": "random,cmu"}  # None: the solver's


def _csv(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def add_parser(sub):
    p = sub.add_parser(
        "eval",
        help="ablation table (articulation / refinement variants) on synthetic data, with speed",
        description=(
            "Fits every method of the paper's ablation to synthetic ground-truth bodies under "
            "several keypoint noise levels and writes table.md, results.json and PNG plots."
        ),
    )
    A.add_out(p, "out/eval")
    p.add_argument("--quick", action="store_true",
                   help=f"small run for tests (size {QUICK['size']}, {QUICK['iterations']} iterations, "
                        f"noise {QUICK['noise']}, set {QUICK['sets']}); explicit options still win")
    p.add_argument("--size", type=A.positive_int, default=None, help=f"frames per test set (default {DEFAULTS['size']})")
    p.add_argument("--iterations", type=A.non_negative_int, default=None,
                   help="refinement iterations (default: the solver's, kama.refine.DEFAULT_ITERATIONS)")
    p.add_argument("--sets", default=None,
                   help=f"test sets, comma separated: random, cmu (default {DEFAULTS['sets']}; "
                        "cmu is skipped with a warning when the mocap data is not available)")
    p.add_argument("--noise", default=None,
                   help=f"noise levels besides gt, comma separated (default {DEFAULTS['noise']})")
    p.add_argument("--methods", default=None, help="only these methods (keys, comma separated)")
    p.add_argument("--batch-size", type=A.positive_int, default=None, help="frames per call, the same for every row (default: the set size)")
    p.add_argument("--seed", type=int, default=0, help="seed of the test sets and the noise")
    p.add_argument("--solver", default=None, choices=("lm", "adam"),
                   help="refinement solver of every refine row (default: kama.refine's)")
    p.add_argument("--no-prior", action="store_true", help="refine without the shipped GMM pose prior")
    p.add_argument("--pose-prior", default=None, help="pose prior file (.npz or SMPLify gmm_08.pkl)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--threads", type=A.positive_int, default=1,
                   help="torch CPU threads during the run (default 1: the per-call tensors are small, and "
                        "on a shared 2-core machine one thread measured several times faster than two)")
    p.set_defaults(func=run)


def run(args) -> int:
    check_output_folder(args.out)
    if args.no_prior and args.pose_prior:
        raise InputError("--no-prior and --pose-prior exclude each other")
    base = QUICK if args.quick else DEFAULTS
    size = args.size if args.size is not None else base["size"]
    iterations = args.iterations if args.iterations is not None else base["iterations"]
    sets = _csv(args.sets if args.sets is not None else base["sets"])
    noise = _csv(args.noise if args.noise is not None else base["noise"])
    if not sets:
        raise InputError("--sets names no test set")
    unknown = [s for s in sets if s not in TEST_SETS]
    if unknown:
        raise InputError(f"--sets: unknown test set(s) {unknown}; available: {', '.join(TEST_SETS)}")
    unknown = [n for n in noise if n not in NOISE_LEVELS]
    if unknown:
        raise InputError(f"--noise: unknown noise level(s) {unknown}; available: {', '.join(NOISE_LEVELS)}")
    methods = _csv(args.methods) if args.methods else None
    unknown = [m for m in methods or () if m not in METHOD_KEYS]
    if unknown:
        raise InputError(f"--methods: unknown method(s) {unknown}; available: {', '.join(METHOD_KEYS)}")
    if "cmu" in sets and not cmu_clips_available():
        if args.sets is not None:
            raise InputError("test set 'cmu' needs the CMU mocap clips, which are not installed (Debian assimp-testmodels)")
        log.warning("kama eval: CMU mocap poses not available, evaluating the 'random' set only")
        sets = tuple(s for s in sets if s != "cmu")
    config = EvalConfig(
        sets=sets, noise=noise, size=size, seed=args.seed, iterations=iterations,
        batch_size=args.batch_size, methods=methods,
        **({"solver": args.solver} if args.solver else {}),
        extra={"quick": bool(args.quick)},
    )
    prior = None if args.no_prior else (args.pose_prior or "shipped")
    with torch_threads(args.threads):
        res = run_table(config, pose_prior=prior)
    paths = save(res, args.out, plots=not args.no_plots)
    sys.stdout.write(to_markdown(res) + "\n")
    sys.stdout.write("wrote " + ", ".join(paths.values()) + "\n")
    return 0
