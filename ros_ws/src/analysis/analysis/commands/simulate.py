"""Time-domain subcommands: simulate (offline hybrid simulation of a scenario)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("simulate", help="offline hybrid simulation of a scenario (plant + control law + network)")
    p.add_argument("scenario", help="built-in scenario name or scenario file (.yaml)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--plant", choices=["nonlinear", "linear", "balanced", "three_phase"], default="nonlinear",
                   help="nonlinear (default) or linear: the scenario's plant model (its plant_model field) as it is "
                        "or linearised; balanced or three_phase: the nonlinear plant of that model, overriding the "
                        "scenario's plant_model")
    p.add_argument("--microgrids", type=int, default=None, metavar="M",
                   help="M networked copies of the scenario's microgrid joined by tie lines, each with its MGC (tie-"
                        "line bias) and LCs, overriding the scenario's microgrids field (1: the single microgrid; the "
                        "networked plant is the balanced nonlinear model, sparse solver)")
    p.add_argument("--no-plot", action="store_true")
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("validate-boundary", help="simulated vs analytic stability boundary (bisection on tau)")
    p.add_argument("--h", default="0.1,0.2,0.3,0.4,0.45,0.52,0.55,0.6,0.65,0.7,0.75,0.8,0.85",
                   help="comma-separated reporting periods in s (default %(default)s)")
    p.add_argument("--case", default="ieee13_microgrid")
    p.add_argument("--plant", choices=["balanced", "three_phase"], default="balanced",
                   help="the nonlinear plant simulated (default %(default)s); the analytic region is always the "
                        "balanced linear model's")
    p.add_argument("--compare", default=None,
                   help="a validation.json (or its directory) of another run at the same h values, put side by side "
                        "in report.md (e.g. the balanced plant's beside the three-phase one's)")
    p.add_argument("--tol", type=float, default=1e-3, help="bisection tolerance in s (default %(default)s)")
    p.add_argument("--scan-step", type=float, default=0.05,
                   help="step in s of the simulated scan of tau over [0, --tau-max] that brackets the crossings "
                        "before the bisections (default %(default)s; halved at an h whose analytic region has a "
                        "narrower band)")
    p.add_argument("--tau-max", type=float, default=0.6, help="top of the scanned delays in s (default %(default)s)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_validate_boundary)
    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=cmd_scenarios)


def cmd_scenarios(args) -> int:
    from ..scenario import builtin_scenarios, load_scenario

    for name in builtin_scenarios():
        print(f"{name:<24} {load_scenario(name).description}")
    return 0


def cmd_simulate(args) -> int:
    import dataclasses

    from ..hybrid import run_scenario
    from ..run_outputs import write_run_outputs
    from ..scenario import load_scenario
    from ..verdict import run_metrics

    sc = load_scenario(args.scenario)
    kind = args.plant
    if kind in ("balanced", "three_phase"):
        sc, kind = dataclasses.replace(sc, plant_model=kind), "nonlinear"
    if args.microgrids is not None:
        if args.microgrids < 1:
            raise ValueError(f"--microgrids must be an integer >= 1 (got {args.microgrids})")
        sc = dataclasses.replace(sc, microgrids=args.microgrids)
    if sc.microgrids > 1:
        return _simulate_networked(sc, kind, args)
    print(f"simulating {sc.name}: {sc.duration_s:g} s, {len(sc.events)} events, {len(sc.phases)} cyber phase(s)")
    print(f"  plant: {sc.plant_model} ({kind})")
    result = run_scenario(sc, kind)
    metrics = run_metrics(result)
    paths = write_run_outputs(result, metrics, args.out, plot=not args.no_plot)
    d = metrics["verdict_detail"]
    print(f"  {metrics['verdict']}: {d['reason']}")
    if result.diverged:
        print(f"  diverged: {result.diverged['message']}")
    for ev in metrics["events"]:
        st = ev["settling_time_s"]
        print(f"  t = {ev['at_s']:7.2f} s {','.join(ev['events']):<28} settles (+-{metrics['band_pu']:g} p.u.) "
              f"{f'in {st:.1f} s' if st is not None else 'not within the stage'}; "
              f"f {ev['f_min_pu']:.4f}..{ev['f_max_pu']:.4f}, V {ev['v_min_pu']:.4f}..{ev['v_max_pu']:.4f}")
    ad = metrics["cyber"]["achieved_delay_s"]
    if ad.get("count"):
        print(f"  achieved sample-to-application delay: mean {ad['mean'] * 1e3:.1f} ms, std {ad['std'] * 1e3:.1f} ms, "
              f"p99 {ad['p99'] * 1e3:.1f} ms over {ad['count']} commands")
    print(f"  {metrics['simulated_s']:.0f} s simulated in {result.wall_s:.1f} s wall "
          f"({metrics['simulated_s'] / max(result.wall_s, 1e-9):.0f}x real time)")
    print("  wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _simulate_networked(sc, kind: str, args) -> int:
    from ..networked_hybrid import run_networked_scenario, write_networked_outputs

    if kind != "nonlinear" or sc.plant_model != "balanced":
        raise ValueError(f"--microgrids {sc.microgrids}: the networked plant is the balanced nonlinear model (got "
                         f"--plant {args.plant}, plant_model {sc.plant_model})")
    print(f"simulating {sc.name}: {sc.duration_s:g} s, {len(sc.events)} events, {len(sc.phases)} cyber phase(s)")
    print(f"  plant: {sc.microgrids} networked microgrids (balanced, nonlinear, sparse)")
    result = run_networked_scenario(sc)
    paths = write_networked_outputs(result, args.out, plot=not args.no_plot)
    import json

    summary = json.loads(paths["summary"].read_text())
    n_lc = sum(1 for n in result.input_names if n.startswith("omega_ref_"))
    print(f"  {result.n_states} differential states; {len(result.samples)} MGCs, {n_lc} LCs")
    if result.diverged:
        print(f"  diverged: {result.diverged['message']}")
    for mg, d in summary["microgrid"].items():
        print(f"  {mg}: f {d['f_min_pu']:.4f}..{d['f_max_pu']:.4f} (end {d['f_end_pu']:.5f}), V {d['v_min_pu']:.4f}.."
              f"{d['v_max_pu']:.4f}, P_tie out {d['p_tie_start_pu']:+.4f} -> {d['p_tie_end_pu']:+.4f} pu")
    print(f"  {summary['simulated_s']:.0f} s simulated in {result.wall_s:.1f} s wall "
          f"({summary['real_time_factor']:.1f}x real time)")
    print("  wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def cmd_validate_boundary(args) -> int:
    import time

    from ..validate import ValidationSettings, validate_boundary, write_validation_outputs

    try:
        hs = [float(x) for x in args.h.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--h must be comma-separated numbers (got {args.h!r})") from None
    if not hs or any(not h > 0 for h in hs):
        raise ValueError(f"--h values must be > 0 (got {args.h!r})")
    if not args.tol > 0:
        raise ValueError(f"--tol must be > 0 (got {args.tol})")
    if not args.scan_step > 0 or not args.scan_step < float("inf"):
        raise ValueError(f"--scan-step must be > 0 (got {args.scan_step})")
    if not args.tau_max > 0 or not args.tau_max < float("inf"):
        raise ValueError(f"--tau-max must be > 0 (got {args.tau_max})")
    settings = ValidationSettings(case=args.case, tol_s=args.tol, scan_step_s=args.scan_step, plant_model=args.plant)
    compare = None
    if args.compare:
        import json
        from pathlib import Path

        cp = Path(args.compare)
        cp = cp / "validation.json" if cp.is_dir() else cp
        try:
            compare = json.loads(cp.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--compare: cannot read {cp}: {exc}") from None
        if "boundaries" not in compare:
            raise ValueError(f"--compare: {cp} is not a validation.json (no 'boundaries')")
    short = [h for h in hs if h < settings.dt_s]
    if short:
        raise ValueError(f"--h value {short[0]:.12g} s is shorter than the integration step "
                         f"dt_s = {settings.dt_s:.12g} s of the validation runs")
    t0 = time.perf_counter()
    res = validate_boundary(hs, settings, tau_max_s=args.tau_max, workers=args.workers)
    res["wall_s"] = time.perf_counter() - t0
    paths = write_validation_outputs(res, args.out, compare=compare)
    paired = sum(r["difference_ms"] is not None for r in res["boundaries"])
    print(f"validated {paired} boundary crossings ({len(res['boundaries']) - paired} unpaired) at {len(hs)} "
          f"reporting periods with {res['simulations']} simulations in {res['wall_s']:.0f} s")
    print("  wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
