"""The `jaxadapt` command: argument parsing only."""

import argparse
import sys


def _simulate(args):
    from .run import run, save_npz
    from .scenario import load

    scenario = load(args.scenario)
    print(f"simulating {args.scenario} to t1 = {scenario.ts[-1]:g} s ...", flush=True)
    result = run(scenario)
    save_npz(args.out, result, {"A_m": scenario.design.A_m, "G0": scenario.design.G0})
    s = result.summary
    print(f"status {s['status']}; final max|y| {s['final_max_abs_y']:.3g}; settling time {s['settling_time']:.3g} s; "
          f"peak |u| {s['peak_abs_u']:.3g}; wrote {args.out}")
    if args.plots:
        from pathlib import Path

        from . import plots

        Path(args.plots).mkdir(parents=True, exist_ok=True)
        for name, fn in plots.FIGURES.items():
            fn(result, scenario, Path(args.scenario).stem, Path(args.plots) / f"{name}.png")
        print(f"plots in {args.plots}")
    return 0 if s["status"] == "ok" else 3


def _reproduce(args):
    from .reproduce import reproduce

    summary = reproduce(args.out, progress=lambda msg: print(msg, flush=True))
    failed = [k for k, v in summary.items() if not v["settled"]]
    print(f"wrote figures and summary.json to {args.out}" + (f"; NOT settled: {failed}" if failed else "; every scenario settled"))
    return 0 if not failed else 3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="jaxadapt", description="Adaptive observer-based output-feedback regulation, in JAX.")
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate one scenario file")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, help="RUN.npz to write")
    p.add_argument("--plots", help="folder for PNG plots")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("reproduce", help="the paper's Section 4: figures and summary.json")
    p.add_argument("--out", default="reproduce", help="output folder (default: ./reproduce)")
    p.set_defaults(func=_reproduce)
    for name, module, helptext in (("sweep", "sweep.cli", "batch Monte-Carlo sweep"), ("tune", "tune.cli", "gradient-based tuning")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("file")
        p.add_argument("--out", required=True)
        p.add_argument("--resume", action="store_true")
        if name == "sweep":
            p.add_argument("--devices", type=int, default=None, help="host devices to shard over")
        p.set_defaults(func=lambda a, module=module: __import__(f"jaxadapt.{module}", fromlist=["main"]).main(a))
    args = parser.parse_args(argv)
    if getattr(args, "devices", None):
        import os

        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={args.devices}"
        )
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from .scenario import ScenarioError

    try:
        return args.func(args)
    except ScenarioError as e:
        print(f"jaxadapt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxadapt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
