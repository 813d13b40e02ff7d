"""`jaxadapt sweep FILE --out DIR [--resume] [--devices N]` (argument handling only)."""

from pathlib import Path


def main(args) -> int:
    """Run the sweep file `args.file` into `args.out`; 0 when every rollout ran
    (failed rollouts are results, not errors), 2 on an invalid file or folder."""
    import jax

    from .report import headline
    from .runner import run_sweep
    from .spec import load_spec

    spec = load_spec(args.file)
    devices = jax.devices()
    if getattr(args, "devices", None):
        devices = devices[: args.devices]
    print(
        f"sweep {spec.name}: {spec.total} rollouts ({len(spec.cases)} case(s) x {len(spec.controllers)} "
        f"controller(s)), chunks of {spec.chunk}, {spec.lanes} lanes x {len(devices)} device(s) "
        f"[{devices[0].platform}]; out {args.out}",
        flush=True,
    )
    summary = run_sweep(spec, args.out, resume=bool(getattr(args, "resume", False)), devices=devices)
    for group in summary["groups"]:
        print("  " + headline(group))
    out = Path(args.out)
    print(f"wrote {out / 'rollouts.csv'}, {out / 'summary.json'} and {out / 'plots'}/")
    return 0
