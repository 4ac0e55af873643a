"""`mgncs boundary`: the stability boundary traced per h (bracketing + brentq in τ), for the built-in case, a
model file or M networked microgrids, in this process or on Dask workers (analysis.boundary)."""

from __future__ import annotations

import json
from dataclasses import asdict

from .plant import parse_loads
from .region import parse_range


def register(sub) -> None:
    p = sub.add_parser("boundary", help="stability boundary per reporting period, traced directly (large systems)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--case", default=None, help="built-in case name or case file (default: ieee13_microgrid)")
    src.add_argument("--model", default=None, help="user state-space model (.npz/.mat/.json), as for mgncs region")
    src.add_argument("--large", type=int, default=None, metavar="M",
                     help="M networked copies of the case joined by tie lines (sim_plant.networked)")
    p.add_argument("--controller", choices=["exact", "paper"], default=None,
                   help="--case/--model: the exact discrete controller (default) or the paper's K")
    p.add_argument("--loads", default=None, help="switchable loads served, e.g. '671,675'")
    p.add_argument("--topology", choices=["ring", "chain"], default="ring", help="--large: how the ties run")
    p.add_argument("--tie", default=None, metavar="R,X",
                   help="--large: tie-line series impedance in ohm on the tie bus's base (default 3.5,11.3)")
    p.add_argument("--tie-bias", type=float, default=None,
                   help="--large: tie-line bias beta in p.u. power per p.u. frequency (default: 10 x the copy's "
                        "governor response; 0: none)")
    p.add_argument("--load-spread", type=float, default=0.1,
                   help="--large: copies 2..M scale their loads by U[1-s, 1+s] (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="--large: seed of the load scales; also the ARPACK start")
    p.add_argument("--dense-below", type=int, default=None,
                   help="--large: use the dense evaluator below this many states (default 2100; 0: always "
                        "matrix-free)")
    p.add_argument("--h", default="0.05:0.6:12", help="reporting periods START:STOP:N in s (default %(default)s)")
    p.add_argument("--tau-max", type=float, default=1.0, help="largest delay examined in s (default %(default)s)")
    p.add_argument("--tau-scan", type=int, default=21,
                   help="delays scanned per h to bracket the boundary (default %(default)s)")
    p.add_argument("--tol", type=float, default=1e-4, help="boundary tolerance in s (default %(default)s)")
    p.add_argument("--workers", type=int, default=None,
                   help="run one task per h on a local Dask cluster of this many processes")
    p.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (instead of --workers)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_boundary)


def source_from(args) -> dict:
    if args.large is not None:
        from sim_plant.networked import DEFAULT_TIE_R_OHM, DEFAULT_TIE_X_OHM, NetworkSpec

        if args.large < 1:
            raise ValueError(f"--large must be >= 1 microgrids (got {args.large})")
        if args.controller == "paper":
            raise ValueError("--controller paper: the networked model has the exact controller only")
        r, x = DEFAULT_TIE_R_OHM, DEFAULT_TIE_X_OHM
        if args.tie is not None:
            try:
                r, x = (float(v) for v in args.tie.split(","))
            except ValueError:
                raise ValueError(f"--tie must be R,X in ohm (got {args.tie!r})") from None
        loads = parse_loads(args.loads)
        spec = NetworkSpec(n_microgrids=args.large, topology=args.topology, tie_r_ohm=r, tie_x_ohm=x,
                           load_spread=args.load_spread, seed=args.seed, case=args.case or "ieee13_microgrid",
                           loads=None if loads is None else tuple(loads))
        spec.check()
        out = {"kind": "large", "spec": asdict(spec), "tie_bias_pu": args.tie_bias}
        if args.dense_below is not None:
            out["dense_below"] = args.dense_below
        return out
    if args.model:
        return {"kind": "model", "path": args.model, "controller": args.controller}
    return {"kind": "case", "case": args.case or "ieee13_microgrid", "loads": parse_loads(args.loads),
            "controller": args.controller or "exact"}


def cmd_boundary(args) -> int:
    from ..boundary import BoundarySettings, trace_boundary, write_boundary_outputs

    hs = parse_range(args.h, "h", positive=True)
    if args.workers is not None and args.scheduler is not None:
        raise ValueError("give --workers or --scheduler, not both")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1 (got {args.workers})")
    settings = BoundarySettings(tau_max_s=args.tau_max, n_scan=args.tau_scan, tol_s=args.tol,
                                seed=args.seed)
    settings.check()
    result = trace_boundary(source_from(args), hs, settings, workers=args.workers, scheduler=args.scheduler)
    paths = write_boundary_outputs(result, args.out, plot=not args.no_plot)
    print(json.dumps({"h_values": int(hs.size), "evaluations": result.times_s["evaluations"],
                      "time_s": round(result.times_s["total"], 3), "engine": result.engine,
                      "files": {k: str(v) for k, v in paths.items()}}, indent=1))
    return 0
