"""`jaxadapt tune TUNE.toml --out DIR [--resume]`: train (the gradient path, or the
baseline `[optimizer] method` names), write the tuned scenario, validate on held-out
rollouts. The work is in `train`, `search`, `validate` and `scenario_config`."""

import copy
import sys
from pathlib import Path

import numpy as np

from ..errors import ScenarioError
from ..files import atomic_write
from ..scenario import load, to_toml
from .params import Tunable

TUNED = "tuned.toml"
#: what `jaxadapt tune` writes into its folder (checked before it starts)
OUTPUT_FILES = (
    "checkpoint.npz",
    "checkpoint.prev.npz",
    "search.pkl",
    "search.prev.pkl",
    "history.csv",
    "loss.png",
    TUNED,
    "validation.json",
    "validation.md",
)


def scenario_config(base_config: dict, tunable: Tunable) -> dict:
    """The base scenario's config with the tuned constants: G0 (matrix), A_m, Q, mu,
    sigma0, K0, gammas and K_init (the centre of the random K(0))."""
    d = tunable.design()
    cfg = copy.deepcopy(base_config)
    cfg["observer"].pop("poles", None)
    cfg["observer"]["G0"] = np.asarray(d.G0)
    cfg["observer"]["gamma"] = float(d.gamma_theta)
    c = cfg["controller"]
    c.update(
        A_m=np.asarray(d.A_m),
        gamma=float(d.gamma_k),
        sigma0=float(d.sigma0),
        K0=float(d.K0),
        Q=np.asarray(d.Q),
        mu=float(d.mu),
        K_init=np.asarray(tunable.initial_gain()),
    )
    return cfg


def write_tuned(out: Path, problem, tunable: Tunable):
    """DIR/tuned.toml, checked by loading it back as a scenario before it replaces
    anything (constants that make no valid scenario, e.g. from a diverged training,
    are an error naming the optimiser's settings)."""
    cfg = scenario_config(problem.base.config, tunable)
    line = lambda x: str(x).replace("\n", "\\n").replace("\r", "\\r")  # noqa: E731 - a comment stays one line
    header = (
        f"# Tuned by `jaxadapt tune {line(problem.path)}` from the base scenario "
        f"{line(problem.config['problem']['base'])}.\n"
        f"# Method: {problem.config['optimizer']['method']}. "
        f"Trained leaves: {', '.join(problem.config['tunable']['train'])}.\n"
    )
    path, loaded = out / TUNED, []

    def write_checked(tmp):
        Path(tmp).write_text(header + to_toml(cfg))
        try:
            loaded.append(load(tmp))
        except ScenarioError as e:
            raise ScenarioError(
                f"{path}: not written, the tuned constants make no valid scenario ({e}); the training "
                "diverged: lower [optimizer] learning_rate or clip_norm"
            ) from None

    atomic_write(path, write_checked)
    return loaded[0]


def _plan(problem) -> str:
    """What the run will spend, in words."""
    method, sc = problem.config["optimizer"]["method"], problem.config["search"]
    if method == "adam":
        return f"adam, {problem.config['optimizer']['iterations']} iterations of {problem.config['batch']['size']} rollouts"
    limit = f"{sc['rollouts']} rollout evaluations" if sc["budget"] == "rollouts" else f"{sc['seconds']:g} s"
    return f"{method}, {limit} in steps of {sc['population']} + 1 candidates on {sc['batch_size']} rollouts"


def main(args) -> int:
    from ..assemble import vmap_calls_lapack
    from ..files import check_dir
    from .config import load_problem
    from .objective import batch_mesh
    from .train import check_fresh

    problem = load_problem(args.file)
    out = check_dir(args.out, "--out", files=OUTPUT_FILES)
    method = problem.config["optimizer"]["method"]
    check_fresh(out, args.resume, method)
    from .search import gradient_budget, search
    from .train import plot_history, train
    from .validate import markdown, training_solve, training_solve_warning, validate, write

    for w in problem.warnings:
        print(f"jaxadapt: warning: {w}", file=sys.stderr)
    for w in problem.base.warnings:
        print(f"jaxadapt: warning: [problem] base: {w}", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    base, size = problem.base, problem.config["batch"]["size"]
    one = vmap_calls_lapack(base.plant, np.shape(base.initial.plant), base.design.C.shape[0])
    if one and batch_mesh(size).size > 1:
        print(
            "jaxadapt: note: the plant's vector field calls LAPACK (jnp.linalg), which tuning batches: its "
            "rollouts run one program at a time, since such programs side by side can hang XLA's CPU client",
            file=sys.stderr,
        )
    print(
        f"tuning {problem.path}: {_plan(problem)}, {problem.config['objective']['t1']:g} s each; "
        f"training {', '.join(problem.config['tunable']['train'])}; "
        f"{batch_mesh(size, one).size} device(s)",
        flush=True,
    )
    if method == "adam":
        result = train(problem, out, resume=args.resume)
        budget = gradient_budget(problem, result.history)
    else:
        result = search(problem, out, resume=args.resume)
        budget = result.budget
    if result.resumed_from:
        print(f"resumed from iteration {result.resumed_from}")
    plot_history(result.history, out / "loss.png", title=f"jaxadapt tune {Path(args.file).name}")
    tuned = write_tuned(out, problem, result.tunable)
    print(f"wrote {out / TUNED}, {out / 'history.csv'}, {out / 'loss.png'}", flush=True)
    for w in tuned.warnings:
        print(f"jaxadapt: warning: {TUNED}: {w}", file=sys.stderr)
    report = validate(problem, tuned, progress=lambda m: print(m, flush=True))
    from .train import constants

    report["warnings"] = {
        "file": list(problem.warnings),
        "base": list(problem.base.warnings),
        "tuned": list(tuned.warnings),
    }
    report["default_constants"] = constants(problem.tunable)
    report["tuned_constants"] = constants(result.tunable)
    report["training"] = {
        "iterations": len(result.history),
        "first_loss": result.history[0]["loss"],
        "last_loss": result.history[-1]["loss"],
        "seconds": sum(r["seconds"] for r in result.history),
    }
    report["budget"] = budget
    write(report, out)
    if problem.config["validate"]["check_training_solve"]:
        tunables = {"default": problem.tunable, "tuned": result.tunable}
        report["training_solve"] = training_solve(problem, tunables, progress=lambda m: print(m, flush=True))
        write(report, out)
        if w := training_solve_warning(report["training_solve"]):
            print(f"jaxadapt: warning: {w}", file=sys.stderr)
    print(markdown(report))
    print(f"wrote {out / 'validation.json'} and {out / 'validation.md'}")
    return 0
