"""`jaxadapt sweep FILE --out DIR [--resume] [--devices N]` (argument handling only)."""

import sys
from pathlib import Path


def main(args) -> int:
    """Run the sweep file `args.file` into `args.out`; 0 when every rollout ran
    (failed rollouts are results, not errors), 2 on an invalid file or folder."""
    import jax

    from ..files import check_dir
    from .report import headline
    from .runner import run_sweep, sweep_devices
    from .spec import check_engine, check_sweep_memory, load_spec
    from .store import OUTPUT_DIRS, OUTPUT_FILES

    spec = load_spec(args.file)
    if getattr(args, "engine", None):
        spec = spec.with_engine(args.engine)
    out = check_dir(args.out, "--out", files=OUTPUT_FILES, dirs=OUTPUT_DIRS)
    if (out / "plots").is_dir():  # a plot's name taken by a folder: found now, not after the rollouts
        from .plots import FIGURES

        check_dir(out / "plots", "--out", files=[f"{name}.png" for name in FIGURES])
    devices = jax.devices()
    if getattr(args, "devices", None):
        devices = devices[: args.devices]
    check_engine(spec)
    if len(safe := sweep_devices(spec, devices)) < len(devices):
        print(
            "jaxadapt: note: the plant's vector field calls LAPACK (jnp.linalg), which --engine diffrax batches: "
            "it runs on one device, since such programs side by side can hang XLA's CPU client "
            "(the default engine runs it on every core)",
            file=sys.stderr,
        )
        devices = safe
    check_sweep_memory(spec, len(devices))
    for case in spec.cases:
        for w in case.scenario.warnings:
            print(f"jaxadapt: warning: case {case.name}: {w}", file=sys.stderr)
    print(
        f"sweep {spec.name}: {spec.total} rollouts ({len(spec.cases)} case(s) x {len(spec.controllers)} "
        f"controller(s)), chunks of {spec.chunk}, {spec.lanes} lanes x {len(devices)} device(s), "
        f"engine {spec.engine} "
        f"[{devices[0].platform}]; out {args.out}",
        flush=True,
    )
    summary = run_sweep(spec, args.out, resume=bool(getattr(args, "resume", False)), devices=devices)
    for group in summary["groups"]:
        print("  " + headline(group, summary["units"]["u"]))
    out = Path(args.out)
    print(f"wrote {out / 'rollouts.csv'}, {out / 'summary.json'} and {out / 'plots'}/")
    return 0
