"""`halo grasps`, `drift`, `probe`, `toy`, `explain`, `report`: why a policy succeeded or failed."""

from __future__ import annotations

from pathlib import Path

from halo_policy.cli.common import _write_json


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"expected comma-separated integers such as 1,2,4, got {text!r}") from None


def _show_and_save(result: dict, out: Path, format_fn, plot_fn) -> None:
    """An analysis command's ending: the table printed, the same figures as JSON, the plot beside it."""
    print(format_fn(result))
    _write_json(out, result)
    png = plot_fn(result, out.with_suffix(".png"))
    print(f"written to {out} and {png}")


def _cmd_grasps(args) -> None:
    from halo_policy.analysis.grasps import format_grasps, grasp_summary, load_eval, plot_grasps

    summary = grasp_summary(load_eval(args.eval), args.object, source=args.eval)
    _show_and_save(summary, Path(args.out) if args.out else Path(args.eval).with_name("grasps.json"),
                   format_grasps, plot_grasps)


def _cmd_drift(args) -> None:
    from halo_policy.analysis.drift import drift, format_drift, plot_drift

    result = drift(args.run, task=args.task, data=args.data, episodes=args.episodes, bins=args.bins,
                   weights=args.weights, workers=args.workers, max_steps=args.max_steps,
                   progress=not args.no_progress)
    _show_and_save(result, Path(args.out) if args.out else Path(args.run) / "drift.json", format_drift, plot_drift)


def _cmd_probe(args) -> None:
    from halo_policy.analysis.probe import format_probe, plot_probe, probe

    result = probe(args.data, backbone=args.backbone, weights=args.weights, bins=args.bins, folds=args.folds,
                   progress=not args.no_progress, pixel_reader=tuple(args.pixel_reader or ()),
                   pixel_iters=args.pixel_iters, pixel_shift=args.pixel_shift)
    _show_and_save(result, Path(args.out) if args.out else Path(args.data) / "probe.json", format_probe, plot_probe)


def _cmd_toy(args) -> None:
    from halo_policy.analysis.toy import ToyConfig, format_toy, plot_toy, run_toy

    cfg = ToyConfig(ks=_int_list(args.k), contexts=_int_list(args.context), bits=_int_list(args.bits),
                    steps=args.steps, seed=args.seed)
    result = run_toy(cfg, progress=not args.no_progress, workers=args.workers)
    _show_and_save(result, Path(args.out), format_toy, plot_toy)


def _cmd_explain(args) -> None:
    from halo_policy.analysis.explain import explain

    out = Path(args.out) if args.out else Path(args.run) / "explain" / f"seed_{args.seed}"
    r = explain(args.run, seed=args.seed, task=args.task, out=out, weights=args.weights, views=args.views,
                max_steps=args.max_steps, attribution_steps=args.attribution or (),
                attribution_target=args.target, gradient=args.gradient)
    print(f"{r['task']} seed {r['seed']}: {r['policy']} ({r['attention']}, k={r['k']}) "
          f"{'success' if r['success'] else 'failure'} in {r['steps']} steps, {len(r['queries'])} decisions")
    print("events: " + (", ".join(f"{e['name']} at {e['step']}" for e in r["events"]) or "none"))
    for v in r["views"]:
        q = r["queries"][v["query"]]
        merged = q["layers"][-1]["merged"] if q["layers"] else []
        picked = ", ".join(f"{m['kind']}@{m['step']} ({m['weight']:.2f})" for m in merged[:5])
        print(f"  step {v['step']:>4}: {picked}")
    for a in r["attributions"]:
        top = sorted(range(len(a["frame_share"])), key=lambda i: -a["frame_share"][i])[:4]
        print(f"  Grad-CAM at step {a['step']}: largest shares at steps "
              + ", ".join(f"{i * a['stride']} ({a['frame_share'][i]:.0%})" for i in top)
              + f"; replay equals the closed loop: {a['matches_closed_loop']}")
    print(f"written to {out / 'explain.json'} and {out / 'explain.html'}")


def _cmd_report(args) -> None:
    from halo_policy.analysis.report import build_report, format_report_index

    index = build_report(args.dir, out=args.out)
    print(format_report_index(index))
    if args.check:
        from halo_policy.analysis.browser import render_page

        shot = Path(index["html"]).with_name("report_screenshot.png")
        seen = render_page(index["html"], shot)
        print(f"headless Chromium: {seen['images_loaded']}/{seen['images_total']} images loaded, "
              f"{len(seen['console_errors'])} console errors; screenshot {shot}")
        for err in seen["console_errors"]:
            print(f"  console error: {err}")
        if seen["console_errors"] or seen["images_loaded"] != seen["images_total"]:
            raise ValueError("the report does not render cleanly (see above)")


def add_commands(sub) -> None:
    gr = sub.add_parser("grasps", help="where the hand closed the gripper, from a `halo eval` result")
    gr.add_argument("eval", help="results JSON written by `halo eval`")
    gr.add_argument("--object", required=True, help="the annotated object the closes should pick up, e.g. block")
    gr.add_argument("--out", default=None, help="results JSON (default: grasps.json beside EVAL; the plot beside it)")
    gr.set_defaults(fn=_cmd_grasps)

    dr = sub.add_parser("drift", help="JS divergence of a policy's actions from the expert's, same initial states")
    dr.add_argument("--run", required=True)
    dr.add_argument("--task", default=None, help="defaults to the run's task")
    dr.add_argument("--data", default=None, help="the demonstrations (default: the run's dataset)")
    dr.add_argument("--episodes", type=int, default=10, help="demonstrations to start from (validation ones first)")
    dr.add_argument("--bins", type=int, default=5, help="fixed bins per action dimension over [-1, 1]")
    dr.add_argument("--weights", default="last", choices=("best", "last"))
    dr.add_argument("--workers", type=int, default=1)
    dr.add_argument("--max-steps", type=int, default=None)
    dr.add_argument("--out", default=None, help="results JSON (default: RUN/drift.json; the plot beside it)")
    dr.add_argument("--no-progress", action="store_true")
    dr.set_defaults(fn=_cmd_drift)

    pr = sub.add_parser("probe", help="how well one frame's frozen features tell the hidden state, over the episode")
    pr.add_argument("--data", required=True)
    pr.add_argument("--backbone", default="efficientnet_lite0")
    pr.add_argument("--weights", default=None)
    pr.add_argument("--bins", type=int, default=10, help="points of normalised episode time probed")
    pr.add_argument("--folds", type=int, default=5, help="cross-validation folds over episodes")
    pr.add_argument("--pixel-reader", action="append", metavar="CAMERA/OBJECT",
                    help="also train a conv net on the raw frames to place this object's box, one fifth of the "
                         "episodes held out (repeatable; keys as in the box table, e.g. agentview/cube0)")
    pr.add_argument("--pixel-iters", type=int, default=2000, help="training steps of each --pixel-reader net")
    pr.add_argument("--pixel-shift", type=int, default=0, metavar="PX",
                    help="move each --pixel-reader training image (and its box) by up to PX pixels: new layouts")
    pr.add_argument("--out", default=None, help="results JSON (default: DATA/probe.json; the plot beside it)")
    pr.add_argument("--no-progress", action="store_true")
    pr.set_defaults(fn=_cmd_probe)

    ty = sub.add_parser("toy", help="the k-versus-N retrieval study on synthetic memories")
    ty.add_argument("--k", default="1,2,4,8,16")
    ty.add_argument("--context", default="64,256,1024", help="memory sizes N")
    ty.add_argument("--bits", default="1,2,4,8", help="bits of information the answer needs")
    ty.add_argument("--steps", type=int, default=300, help="updates per cell at most")
    ty.add_argument("--seed", type=int, default=0)
    ty.add_argument("--workers", type=int, default=2, help="cells trained in parallel processes (one per core)")
    ty.add_argument("--out", default="toy/toy.json", help="results JSON (the heat map beside it)")
    ty.add_argument("--no-progress", action="store_true")
    ty.set_defaults(fn=_cmd_toy)

    xp = sub.add_parser("explain", help="retrieval views (and Grad-CAM maps) of one closed-loop episode")
    xp.add_argument("--run", required=True)
    xp.add_argument("--task", default=None, help="defaults to the run's task")
    xp.add_argument("--seed", type=int, required=True)
    xp.add_argument("--out", default=None, help="output folder (default: RUN/explain/seed_S)")
    xp.add_argument("--weights", default="last", choices=("best", "last"))
    xp.add_argument("--views", type=int, default=8, help="decision points shown in detail")
    xp.add_argument("--max-steps", type=int, default=None)
    xp.add_argument("--attribution", type=int, action="append", metavar="STEP",
                    help="Grad-CAM of the history frames for the action at this control step (repeatable)")
    xp.add_argument("--target", default="norm", help="attribution target: norm, or an action dim index")
    xp.add_argument("--gradient", default="hard", choices=("hard", "straight-through"))
    xp.set_defaults(fn=_cmd_explain)

    rp = sub.add_parser("report", help="one static HTML page from a bench, eval or analysis directory")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None, help="HTML file (default: DIR/report.html)")
    rp.add_argument("--check", action="store_true",
                    help="open it in headless Chromium: every image loads, no console errors, a screenshot")
    rp.set_defaults(fn=_cmd_report)
