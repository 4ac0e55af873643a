"""Monte-Carlo subcommand: second-moment growth rate from N seeded time-domain runs on Dask (analysis.montecarlo)."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "montecarlo",
        help="second-moment growth rate from N seeded time-domain runs (Dask), against log(rho2)/h",
        description="Runs N seeds of the scenario's free response after a small kick of the MGC integrators "
                    "(the scenario's cyber link, its events left out) on a Dask cluster and estimates the growth "
                    "rate of the mean of ||x - x_op||^2 at the sampling instants, with a bootstrap confidence "
                    "interval over runs. The numbers do not depend on the number of workers.")
    p.add_argument("scenario", help="built-in scenario name (mgncs scenarios) or scenario file (.yaml)")
    p.add_argument("--runs", type=int, default=100, help="number of seeded runs (default %(default)s)")
    p.add_argument("--duration", type=float, default=120.0,
                   help="length of each run in s (default %(default)s; the scenario's own length is not used)")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed of the runs' seeds and of the bootstrap (default: the scenario's seed)")
    p.add_argument("--plant", choices=["nonlinear", "linear"], default="nonlinear")
    p.add_argument("--kick", type=float, default=1e-2,
                   help="kick of the MGC f and V integrators in p.u. at the start of the last cyber phase "
                        "(default %(default)s)")
    p.add_argument("--fit-from", type=float, default=None,
                   help="start of the fit window in s (default: 2/3 of the way from the kick to the end)")
    p.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples (default %(default)s)")
    p.add_argument("--no-rho2", action="store_true",
                   help="skip the mean-square analysis (log(rho2)/h of analysis.mean_square for the scenario's link)")
    p.add_argument("--rho2-bins", type=int, default=16, help="delay bins of that analysis (default %(default)s)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes of the local Dask cluster, one thread each (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (e.g. tcp://host:8786) instead of a local cluster; "
                        "its workers need mgncs installed")
    p.add_argument("--connect-timeout", type=float, default=None,
                   help="seconds to wait for --scheduler (default 5)")
    p.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_montecarlo)


def cmd_montecarlo(args) -> int:
    from ..montecarlo import (
        DEFAULT_CONNECT_TIMEOUT_S,
        MonteCarloError,
        MonteCarloSettings,
        run_montecarlo,
        write_outputs,
    )
    from ..scenario import load_scenario

    if args.workers is not None and args.scheduler:
        raise ValueError("--workers sizes the local cluster; with --scheduler the cluster's own workers run")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1 (got {args.workers})")
    timeout = DEFAULT_CONNECT_TIMEOUT_S if args.connect_timeout is None else args.connect_timeout
    if not timeout > 0:
        raise ValueError(f"--connect-timeout must be > 0 s (got {args.connect_timeout})")
    settings = MonteCarloSettings(runs=args.runs, duration_s=args.duration, seed=args.seed, plant=args.plant,
                                  kick_pu=args.kick, fit_from_s=args.fit_from, bootstrap=args.bootstrap,
                                  rho2=not args.no_rho2, rho2_bins=args.rho2_bins)
    settings.check()  # before loading anything: a bad option is named at once
    sc = load_scenario(args.scenario)
    from ..scenario import require_single_microgrid

    require_single_microgrid(sc, "mgncs montecarlo")
    ph = sc.phases[-1]
    print(f"montecarlo {sc.name}: {settings.runs} runs of {settings.duration_s:g} s, {settings.plant} plant, "
          f"h = {ph.h_s:g} s, mean total delay {ph.link.nominal_total_delay_s * 1e3:.1f} ms, "
          f"base seed {sc.seed if settings.seed is None else settings.seed}")
    try:
        res = run_montecarlo(sc, settings, workers=args.workers, scheduler=args.scheduler,
                             connect_timeout_s=timeout, progress=not args.no_progress)
    except MonteCarloError as exc:
        print(f"mgncs montecarlo: {exc}", file=sys.stderr)
        return 1
    eng, tim, est = res["engine"], res["timing"], res["estimate"]
    print(f"  {res['runs']} runs on {eng['workers']} Dask worker(s) at {eng['scheduler']} in "
          f"{tim['runs_wall_s']:.1f} s (a run: {tim['per_run_wall_s_mean']:.2f} s mean, "
          f"{tim['per_run_wall_s_max']:.2f} s max); {res['diverged_runs']} diverged")
    dropped = res["run_setup"]["events_dropped"] + res["run_setup"]["perturbations_dropped"]
    if dropped:
        print(f"  left out of the runs: {', '.join(dropped)}; kick {res['run_setup']['kick_pu']:g} p.u. at "
              f"{res['run_setup']['kick_at_s']:g} s")
    lam = est.get("growth_rate_per_s")
    if lam is None:
        print(f"  no estimate: {est['reason']}")
    else:
        lo, hi = est["ci_per_s"]
        dlo, dhi = est["delta_method_ci_per_s"]
        r2, (r2lo, r2hi) = est["rho2_per_step"], est["rho2_per_step_ci"]
        a, b = est["fit_window_s"]
        print(f"  growth rate of E||x||^2   : {lam:+.5f} 1/s, {100 * est['confidence']:.0f} % CI [{lo:+.5f}, "
              f"{hi:+.5f}] (bootstrap, {est['bootstrap']} resamples; delta method [{dlo:+.5f}, {dhi:+.5f}])")
        print(f"  per step (rho2 estimate)  : {r2:.5f} [{r2lo:.5f}, {r2hi:.5f}] at h = {est['h_s']:g} s; "
              f"fit over {a:.1f}..{b:.1f} s ({est['fit_samples']} samples)" + (f", {est['fit_note']}"
                                                                              if est["fit_note"] else ""))
        if est.get("almost_sure_rate_per_s") is not None:
            print(f"  per-run slopes (a.s. rate): {est['almost_sure_rate_per_s']:+.5f} 1/s mean, "
                  f"{est['almost_sure_rate_std_per_s'] or 0:.5f} std")
        print(f"  runs that carry the mean  : {est['effective_runs_min']:.1f} of {res['runs']} at least "
              f"(effective sample size over the fit window)")
        if est["heavy_tail_warning"]:
            print(f"  WARNING: {est['heavy_tail_warning']}")
        ms = res["mean_square"]
        if ms.get("available"):
            inside = "inside" if ms.get("inside_ci") else "OUTSIDE"
            print(f"  mean-square analysis      : log(rho2)/h = {ms['log_rho2_over_h_per_s']:+.5f} 1/s "
                  f"(rho2 = {ms['rho2']:.5f}), {inside} the interval")
        else:
            print(f"  mean-square analysis      : not compared ({ms['reason']})")
        det = res["deterministic"]
        if det.get("available"):
            print(f"  constant mean delay       : 2 log(rho)/h = {det['sq_growth_rate_per_s']:+.5f} 1/s "
                  f"(rho = {det['rho']:.5f} at tau = {det['tau_s'] * 1e3:.1f} ms)")
    paths = write_outputs(res, args.out, plot=not args.no_plot)
    print("  wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
