"""`mgncs campaign`: a controller through a matrix of cyber conditions, predicted against observed
(analysis.campaign)."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="run a test campaign: every cell of a matrix of cyber conditions predicted by the analyser and "
             "observed in a run; one table, plots and an HTML page",
        description="Reads a campaign file (or a built-in campaign: grid24) and runs every cell -- base scenario x h x "
                    "delay x jitter x loss x DoS -- on a Dask cluster: the analyser's verdict (exact constant-delay, "
                    "mean-square or periodic-DoS radius) and distance to the boundary, and the verdict of a run after "
                    "a kick of the MGC integrators (ROS 2 graph in lockstep, recorded; or the offline simulator). "
                    "Writes campaign.csv, campaign.json, campaign.png, index.html and cells/<id>/ into --out. "
                    "Exit status 0 when every judged cell agrees, 3 when some disagree, 1 when a cell failed to run.")
    p.add_argument("campaign", help="campaign file (.yaml) or built-in campaign name")
    p.add_argument("--out", required=True,
                   help="output directory (an existing campaign there is moved to OUT.previous)")
    p.add_argument("--runner", choices=["ros", "offline"], default=None,
                   help="override the file's runner: ros (mgncs run, recorded) or offline (hybrid simulator)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes of the local Dask cluster, one thread each (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler instead of a local cluster")
    p.add_argument("--connect-timeout", type=float, default=None, help="seconds to wait for --scheduler (default 5)")
    p.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    p.add_argument("--no-plot", action="store_true")
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args) -> int:
    from dataclasses import replace

    from ..campaign import load_campaign, run_and_write

    if args.workers is not None and args.scheduler:
        raise ValueError("--workers sizes the local cluster; with --scheduler the cluster's own workers run")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1 (got {args.workers})")
    if args.connect_timeout is not None and not args.connect_timeout > 0:
        raise ValueError(f"--connect-timeout must be > 0 s (got {args.connect_timeout})")
    spec = load_campaign(args.campaign)
    if args.runner:
        spec = replace(spec, runner=args.runner)
    print(f"campaign {spec.name}: {len(spec.cells)} cells, runner {spec.runner}, {spec.duration_s:g} s per run")
    try:
        res, paths = run_and_write(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                                   connect_timeout_s=args.connect_timeout, progress=not args.no_progress,
                                   plot=not args.no_plot)
    except RuntimeError as exc:
        print(f"mgncs campaign: {exc}", file=sys.stderr)
        return 1
    c, eng = res["counts"], res["engine"]
    print(f"  {c['cells']} cells on {eng['workers']} Dask worker(s) in {res['wall_s']:.1f} s")
    print(f"  judged (at least {res['near_boundary'] * 100:g} % from the analytic boundary): {c['judged']}; "
          f"predicted and observed agree in {c['agree_judged']}; near the boundary: {c['near_boundary']}")
    for r in res["cells"]:
        if r["judged"] and not r["agree"]:
            print(f"  DISAGREE {r['cell']}: h {r['h_s']:g} s, tau {r['delay_s']:g} s, loss {r['loss']:g}: predicted "
                  f"{r['predicted']} (radius {r['predicted_radius']:.4f}), observed {r['observed']} "
                  f"({r['observed_reason']})")
    print("  wrote " + ", ".join(str(p) for p in paths.values()))
    return 0 if c["agree_judged"] == c["judged"] else 3
