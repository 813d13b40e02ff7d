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


def targets(results: Path = RESULTS) -> list[dict]:
    """One row per target: what, value, target, met (None where the issue sets no bound), source."""
    rows = []
    commands, startup, latest = (_load(results / f) for f in ("commands.json", "startup.json", "latest.json"))
    if commands and not commands.get("quick"):
        when = f"commands.json, {commands['date']}"
        sweep = commands.get("sweep")
        if sweep:
            wall = {r["command"]: r["wall_s"] for r in sweep["rows"]}
            cold, ref = (
                wall["jaxadapt sweep (engine, cold cache)"],
                wall["jaxadapt sweep --engine diffrax (cold cache)"],
            )
            rows += [
                dict(
                    what=f"`jaxadapt sweep {sweep['file']}` cold, speed-up over `--engine diffrax` "
                    f"({cold:.1f} s against {ref:.1f} s)",
                    value=round(ref / cold, 2),
                    target=">= 10",
                    met=ref / cold >= 10,
                    source=when,
                ),
                dict(
                    what="the same, cold wall time on 2 cores (stretch)",
                    value=round(cold, 1),
                    target="< 30 s",
                    met=cold < 30,
                    source=when,
                ),
            ]
        grad = commands.get("gradient")
        if grad:
            rows.append(
                dict(
                    what=f"one tuning gradient of {grad['N']} rollouts of {grad['t1']:g} s over its forward batch "
                    f"(peak RSS {grad['gradient_peak_rss_mb']:.0f} MB)",
                    value=round(grad["ratio"], 2),
                    target="<= 5",
                    met=grad["ratio"] <= 5,
                    source=when,
                )
            )
        tune = commands.get("tune")
        if tune:
            now = max(tune["rows"], key=lambda r: r["devices"])
            before = tune["before"]
            ratio = now["steady_s"] / before["steady_s"]
            rows.append(
                dict(
                    what=f"`jaxadapt tune`: s per iteration at batch {tune['batch']} ({now['steady_s']:.2f} s) over the "
                    f"command before issue 8 at {before['batch']} ({before['steady_s']:.2f} s)",
                    value=round(ratio, 2),
                    target="<= 1",
                    met=ratio <= 1,
                    source=when,
                )
            )
    if startup:
        second = startup["best"]["plain"]["second"]
        rows.append(
            dict(
                what="second-run start-up of `jaxadapt simulate jaxadapt/scenarios/fig5.toml`",
                value=round(second, 2),
                target="< 5 s",
                met=second < 5,
                source=f"startup.json, {startup['env']['time']}",
            )
        )
    if latest:
        t = latest["targets"]
        for key, what in [
            ("speedup_vs_scipy_loop", "speed-up over the scipy loop"),
            ("speedup_vs_numpy_rk4_matched", "speed-up over numpy RK4 at matched accuracy"),
            ("ratio_to_arithmetic_limit_tsit5", "ratio to the arithmetic limit, Tsit5"),
            ("ratio_to_arithmetic_limit_rk4", "ratio to the arithmetic limit, RK4"),
        ]:
            if key in t:
                rows.append(
                    dict(
                        what=what + " (to stay as it is or improve)",
                        value=round(t[key]["value"], 2),
                        target=None,
                        met=None,
                        source=f"latest.json, {latest['env'].get('date', '')}",
                    )
                )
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
        " (the third row).",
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
