"""Issue 8's targets in `results/latest.{json,md}`, where the issue asks for them.

Each target is read from the newest full run of the benchmark that measures it beside
its baseline in one run: `bench_commands.py` (`results/commands.json`: the sweep against
`--engine diffrax`, a tuning gradient against its forward pass, `jaxadapt tune` against
the command before issue 8), `startup.py` (`results/startup.json`) and
`bench_throughput.py` (`results/latest.json`'s own ratios). Those scripts call
`update()` after writing, so latest.json holds the table under `issue8_targets` and
latest.md between two markers; `python benchmarks/targets.py` rewrites it by hand.
"""

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
BEGIN = "<!-- issue 8's targets: written by benchmarks/targets.py from commands.json, startup.json, latest.json -->"
END = "<!-- end of issue 8's targets -->"


def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


#: a bound's test of a value
BOUNDS = {">=": lambda v, b: v >= b, "<=": lambda v, b: v <= b, "<": lambda v, b: v < b}


def _row(what: str, value: float, source: str, bound: tuple[str, float] | None = None, unit: str = "") -> dict:
    """A target's row; `met` follows from `bound` (an operator of BOUNDS and a number)."""
    return dict(
        what=what,
        value=value,
        target=f"{bound[0]} {bound[1]:g}{unit}" if bound else None,
        met=BOUNDS[bound[0]](value, bound[1]) if bound else None,
        source=source,
    )


def targets(results: Path = RESULTS) -> list[dict]:
    """One row per target: what, value, target, met (None where the issue sets no bound), source."""
    rows = []
    commands, startup, latest = (_load(results / f) for f in ("commands.json", "startup.json", "latest.json"))
    if commands and not commands.get("quick"):
        when = f"commands.json, {commands['date']}"
        if sweep := commands.get("sweep"):
            wall = {r["command"]: r["wall_s"] for r in sweep["rows"]}
            cold = wall["jaxadapt sweep (engine, cold cache)"]
            ref = wall["jaxadapt sweep --engine diffrax (cold cache)"]
            what = f"`jaxadapt sweep {sweep['file']}` cold, speed-up over `--engine diffrax` ({cold:.1f} s against {ref:.1f} s)"
            rows.append(_row(what, round(ref / cold, 2), when, (">=", 10)))
            rows.append(_row("the same, cold wall time on 2 cores (stretch)", round(cold, 1), when, ("<", 30), " s"))
        if grad := commands.get("gradient"):
            what = (
                f"one tuning gradient of {grad['N']} rollouts of {grad['t1']:g} s over its forward batch "
                f"(peak RSS {grad['gradient_peak_rss_mb']:.0f} MB)"
            )
            rows.append(_row(what, round(grad["ratio"], 2), when, ("<=", 5)))
        if tune := commands.get("tune"):
            now, before = max(tune["rows"], key=lambda r: r["devices"]), tune["before"]
            what = (
                f"`jaxadapt tune`: s per iteration at batch {tune['batch']} ({now['steady_s']:.2f} s) over the "
                f"command before issue 8 at {before['batch']} ({before['steady_s']:.2f} s)"
            )
            rows.append(_row(what, round(now["steady_s"] / before["steady_s"], 2), when, ("<=", 1)))
    if startup:
        what = "second-run start-up of `jaxadapt simulate jaxadapt/scenarios/fig5.toml`"
        second = round(startup["best"]["plain"]["second"], 2)
        rows.append(_row(what, second, f"startup.json, {startup['env']['time']}", ("<", 5), " s"))
    if latest:
        when = f"latest.json, {latest['env'].get('date', '')}"
        for key, what in [
            ("speedup_vs_scipy_loop", "speed-up over the scipy loop"),
            ("speedup_vs_numpy_rk4_matched", "speed-up over numpy RK4 at matched accuracy"),
            ("ratio_to_arithmetic_limit_tsit5", "ratio to the arithmetic limit, Tsit5"),
            ("ratio_to_arithmetic_limit_rk4", "ratio to the arithmetic limit, RK4"),
        ]:
            if key in latest["targets"]:
                value = round(latest["targets"][key]["value"], 2)
                rows.append(_row(what + " (to stay as it is or improve)", value, when))
    return rows


def markdown(rows: list[dict]) -> str:
    yes = {True: "yes", False: "**no**", None: ""}
    lines = [
        BEGIN,
        "",
        "## Issue 8's targets",
        "",
        "Each measured beside its baseline in one run of the benchmark named in the last column"
        " (the ratios of the throughput table are this file's own). The throughput table's"
        " `gradient_over_forward_reverse_mode` is that benchmark's own workload (100 rollouts of 20 s,"
        " `jax.grad` through `jax.vmap(simulate)`), not the issue's gradient, which runs tuning's path"
        " (the row of one tuning gradient).",
        "",
        "| target | value | bound | met | from |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {r['what']} | {r['value']} | {r['target'] or ''} | {yes[r['met']]} | {r['source']} |" for r in rows]
    return "\n".join([*lines, "", END])


def update(results: Path = RESULTS) -> None:
    """Write the targets into latest.json and latest.md (where both exist)."""
    path = results / "latest.json"
    latest = _load(path)
    if latest is None or not (results / "latest.md").exists():
        return
    rows = targets(results)
    latest["issue8_targets"] = rows
    path.write_text(json.dumps(latest, indent=1, default=float))
    md = (results / "latest.md").read_text()
    if BEGIN in md and END in md:
        md = md[: md.index(BEGIN)].rstrip("\n") + md[md.index(END) + len(END) :]
    (results / "latest.md").write_text(md.rstrip("\n") + "\n\n" + markdown(rows) + "\n")


if __name__ == "__main__":
    update()
    print(markdown(targets()))
