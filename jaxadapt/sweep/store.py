"""A sweep's output folder: manifest, atomically written chunks, the final table.

    DIR/manifest.json                       sweep file + base scenario hashes, versions, layout
    DIR/chunks/CASE.CONTROLLER.00000.npz    one chunk of rows (written then renamed)
    DIR/trajectories/CASE.CONTROLLER.npz    optional downsampled traces of the first samples
    DIR/rollouts.csv                        every row, assembled from the chunks in order
    DIR/summary.json, DIR/plots/*.png       see report.py, plots.py

Nothing is ever half-written: every file goes through `atomic_write` (write to a
temporary name in the same folder, then `os.replace`). The manifest records the
sha256 of every chunk and trajectory file (before the file is renamed into
place). `--resume` verifies each chunk against it and recomputes, saying which
on stderr, every chunk that is missing, unrecorded, damaged (hash mismatch) or
unreadable; since a chunk's rows depend only on the seed and the sample indices,
the resumed table is identical to an uninterrupted one.
"""

import csv
import datetime
import hashlib
import io
import json
import math
import os
import sys
from pathlib import Path

import jax
import numpy as np

from .. import __version__
from ..errors import ResumeError
from ..files import atomic_write, npz_bytes, remove_stale_temporaries, sha256_file, write_bytes
from ..machine import cpu, other_xla_flags
from ..metrics import Summary
from .spec import SweepSpec

MANIFEST = "manifest.json"
#: 2: the manifest records each chunk's sha256 under "sha256" (path in DIR -> hex digest)
FORMAT = 2
#: what `jaxadapt sweep` writes into its folder (checked before it starts)
OUTPUT_FILES = (MANIFEST, "rollouts.csv", "summary.json")
OUTPUT_DIRS = ("chunks", "plots", "trajectories")
#: the table's columns, in order (docs/sweeps.md explains each): these, then the
#: plant's sampled columns (`AbstractPlant.columns`: its start and its uncertain
#: parameters; the arm: q1_0, q2_0, L1, L2, M1, M2), then DEVIATIONS and RESULTS
FIXED = ("case", "controller", "index", "seed")
#: relative Frobenius deviations of the initial estimates from the case's base estimates
DEVIATIONS = ("dB_hat0", "dG_hat0", "dK0")
RESULTS = (
    "status",
    "settled",
    "settling_time",
    "final_max_abs_y",
    "peak_abs_u",
    "int_y2",
    "int_u2",
    "max_norm_K",
    "min_certificate_margin",
    "final_B_error",
    "final_G_error",
    "B_hat_settled",
    "G_hat_settled",
    "K_settled",
    "t_final",
    "num_steps",
)


def plant_columns(spec: SweepSpec) -> dict[str, str]:
    """The plant's sampled columns with their plot labels (every case has the same plant kind)."""
    sc = spec.cases[0].scenario
    return type(sc.plant).columns(sc.design.A.shape[0], sc.design.C.shape[0])


def columns(spec: SweepSpec) -> tuple[str, ...]:
    """The table's columns, in order."""
    return (*FIXED, *plant_columns(spec), *DEVIATIONS, *RESULTS)


BOOLS = ("settled", "B_hat_settled", "G_hat_settled", "K_settled")
INTS = ("index", "seed", "num_steps")


def vector_width() -> str:
    """XLA's CPU vector width as `XLA_FLAGS` sets it ("default" if it does not):
    `jaxadapt sweep` asks for 512 bits on an AVX-512 CPU (`jaxadapt.cli`)."""
    width = "default"
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_cpu_prefer_vector_width="):
            width = flag.split("=", 1)[1]
    return width


def host() -> dict:
    """What besides the sweep decides a row's last bits: the CPU (its model and vector
    instruction sets) and `XLA_FLAGS` other than the device count and the vector width
    (recorded on their own)."""
    model, flags = cpu()
    return {"cpu": model, "isa": [f for f in ("avx512f", "avx2", "fma") if f in flags], "xla_flags": other_xla_flags()}


def manifest_for(spec: SweepSpec) -> dict:
    return {
        "format": FORMAT,
        "sweep": spec.name,
        "title": spec.title,
        "files": {k: v for k, v in spec.hashes.items() if k != "config"},
        "config_sha256": spec.hashes["config"],
        "jaxadapt_version": __version__,
        "jax_version": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "seed": spec.seed,
        "chunk": spec.chunk,
        "lanes": spec.lanes,
        "engine": spec.engine,
        "vector_width": vector_width(),
        "host": host(),
        "units": [
            {"case": c.name, "controller": k, "n": c.n, "chunks": math.ceil(c.n / spec.chunk)} for c, k in spec.units()
        ],
    }


#: manifest entries that must agree for a resume (what determines the rows)
_IDENTITY = ("format", "config_sha256", "jaxadapt_version", "x64", "engine", "seed", "chunk", "lanes", "units")


def _write_json(path, data):
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(data, indent=2) + "\n"))


#: what a `jaxadapt tune` folder holds (its checkpoints, its result): not a sweep's folder
TUNE_FILES = ("checkpoint.npz", "search.pkl", "tuned.toml")


class Store:
    """The output folder of one sweep. Refuses to mix two different sweeps."""

    def __init__(self, out, spec: SweepSpec, resume: bool = False, writer: bool = True):
        self.out = Path(out)
        self.spec = spec
        self.writer = writer  # only one process of a multi-host run writes
        path = self.out / MANIFEST
        want = manifest_for(spec)
        self._verified: set[str] = set()  # chunk names known good (checked on resume, or written here)
        tuning = [name for name in TUNE_FILES if (self.out / name).exists()]
        if tuning and writer:
            raise ResumeError(f"{self.out} holds a tuning run ({tuning[0]}); choose another --out")
        if path.exists() and (writer or resume):  # other processes of a multi-host run trust process 0
            if not resume:
                raise ResumeError(
                    f"{self.out} already holds a sweep ({MANIFEST}); pass --resume to continue it, "
                    "or choose another --out"
                )
            try:
                have = json.loads(path.read_text())
                if not isinstance(have, dict):
                    raise ValueError("not a JSON object")
                files, hashes = have.get("files", {}), have.get("sha256", {})
                if not (isinstance(files, dict) and isinstance(hashes, dict)):
                    raise ValueError("its files and sha256 entries are not JSON objects")
                if not all(isinstance(v, dict) for v in files.values()):
                    raise ValueError("an entry of its files is not a JSON object")
            except (ValueError, UnicodeDecodeError) as e:
                raise ResumeError(
                    f"{path}: damaged ({e}), so its chunks cannot be verified; remove the folder "
                    "or choose another --out"
                ) from None
            self._check(have, want)
            self.manifest = have
            self.manifest.setdefault("sha256", {})
            self._verify()
        else:
            found = [name for name in ("rollouts.csv", "summary.json", "chunks") if (self.out / name).exists()]
            if found and writer and not resume:
                raise ResumeError(
                    f"{self.out} holds {', '.join(found)} but no {MANIFEST}: not a sweep's folder (another "
                    "command's outputs, or a sweep whose manifest was removed); choose another --out, or pass "
                    "--resume to recompute it in place"
                )
            if resume:
                self._log(f"nothing to resume in {self.out} (no {MANIFEST}): starting the sweep")
            self.manifest = {
                **want,
                "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "sha256": {},
            }
            if writer:
                self.out.mkdir(parents=True, exist_ok=True)
                _write_json(path, self.manifest)

    def _log(self, message: str):
        if self.writer:
            print(f"jaxadapt: {message}", file=sys.stderr, flush=True)

    def _problem(self, path: Path, expect_index=None) -> str | None:
        """Why the file at `path` cannot be used (None: it can)."""
        name = path.relative_to(self.out).as_posix()
        recorded = self.manifest["sha256"].get(name)
        if recorded is None:
            return "not recorded in the manifest"
        try:
            if sha256_file(path) != recorded:
                return "damaged: its sha256 differs from the manifest's"
            with open(path, "rb") as fh, np.load(fh) as f:  # our handle: np.load leaks its own on a bad zip
                data = {key: f[key] for key in f.files}
        except Exception as e:  # truncated, zeroed, unreadable: all the same to a resume
            return f"unreadable ({type(e).__name__})"
        if expect_index is not None and not np.array_equal(data.get("index"), expect_index):
            return "holds other samples than expected"
        return None

    def _verify(self):
        """On resume: check every chunk and trajectory file; say which are recomputed."""
        if self.writer:
            for folder in ("chunks", "trajectories"):
                remove_stale_temporaries(self.out / folder, ".*.npz.*")
            remove_stale_temporaries(self.out / "plots", ".*.png.*")  # a kill while plotting
        paths = [self.chunk_path(c.name, controller, k) for c, controller, k, *_ in self.chunks()]
        for path in paths + [self.trajectory_path(c.name, controller) for c, controller in self.spec.units()]:
            if path.exists() and not path.is_file():  # it could not be written over: say so before any work
                raise ResumeError(f"{path} is not a file, where the sweep writes one: remove it")
        missing, bad = [], []
        for case, controller, k, start, stop in self.chunks():
            path = self.chunk_path(case.name, controller, k)
            if not path.exists():
                missing.append(path.name)
                continue
            problem = self._problem(path, np.arange(start, stop))
            if problem is None:
                self._verified.add(path.name)
            else:
                bad.append(path.name)
                self._log(f"{path}: {problem}; recomputing it")
        for case, controller in self.spec.units():
            path = self.trajectory_path(case.name, controller)
            if path.exists() and (problem := self._problem(path)) is not None:
                self._log(f"{path}: {problem}; recomputing it")
                if self.writer:
                    path.unlink(missing_ok=True)
        total = len(missing) + len(bad) + len(self._verified)
        shown = ", ".join(missing[:8]) + (", ..." if len(missing) > 8 else "")
        self._log(
            f"resuming {self.out}: {len(self._verified)} of {total} chunks verified, recomputing "
            f"{len(missing)} missing" + (f" ({shown})" if missing else "") + f" and {len(bad)} damaged"
        )

    def _record_and_write(self, path: Path, data: dict):
        """Record the file's sha256 in the manifest, then write it (a kill in between
        leaves a recorded but missing file: recomputed on resume)."""
        blob = npz_bytes(data)
        self.manifest["sha256"][path.relative_to(self.out).as_posix()] = hashlib.sha256(blob).hexdigest()
        _write_json(self.out / MANIFEST, self.manifest)
        write_bytes(path, blob)

    def _check(self, have, want):
        """Refuse a resume whose rows would differ; a sweep file or base scenario whose
        text changed but whose table did not (a comment, the layout) is taken, said
        and recorded."""
        sweep_have = have.get("files", {}).get("sweep", {})
        sweep_want = want["files"].get("sweep", {})
        same_table = have.get("config_sha256") == want["config_sha256"]
        if sweep_have.get("sha256") != sweep_want.get("sha256") and not same_table:
            raise ResumeError(
                f"refusing to resume {self.out}: it was started from sweep file {sweep_have.get('path')} "
                f"(sha256 {str(sweep_have.get('sha256'))[:12]}...), but {sweep_want.get('path')} now hashes to "
                f"{str(sweep_want.get('sha256'))[:12]}...; the sweep file changed. Restore it, or run the new "
                "file into another --out folder"
            )
        base_have, base_want = have.get("files", {}).get("base") or {}, want["files"].get("base") or {}
        base_table = base_have.get("config_sha256") is not None and base_have.get("config_sha256") == base_want.get(
            "config_sha256"
        )
        if base_have.get("sha256") != base_want.get("sha256") and not base_table:
            raise ResumeError(
                f"refusing to resume {self.out}: its base scenario changed "
                f"({base_have.get('path')} -> {base_want.get('path')}, different contents); "
                "run into another --out folder"
            )
        for key in _IDENTITY:
            if have.get(key) != want[key]:
                raise ResumeError(
                    f"refusing to resume {self.out}: manifest {key} = {have.get(key)!r}, this run has {want[key]!r}; "
                    "rows would not be comparable. Run into another --out folder"
                )
        # the engine's rows are the same bits at any vector width, the diffrax path's are not
        # (docs/sweeps.md, "Wide vectors"); a manifest from before the width was recorded has none
        width = have.get("vector_width", want["vector_width"])
        if want["engine"] == "diffrax" and width != want["vector_width"]:
            raise ResumeError(
                f"refusing to resume {self.out}: its diffrax-engine rows were computed with XLA's CPU vector "
                f"width {width}, this run has {want['vector_width']} (XLA_FLAGS, or another CPU), and the diffrax "
                "path's rows differ in their last bits between widths. Resume with the XLA_FLAGS of the first run "
                "(--xla_cpu_prefer_vector_width), or run into another --out folder"
            )
        if isinstance(have.get("host"), dict) and have["host"] != want["host"]:
            changed = ", ".join(
                f"{k} {have['host'].get(k)} -> {v}" for k, v in want["host"].items() if have["host"].get(k) != v
            )
            self._log(
                f"resuming {self.out} on another machine or under other XLA_FLAGS ({changed}): the rows "
                "computed now may differ from the earlier ones in their last bits; the manifest records both"
            )
            if self.writer:
                have["resumed_on"] = [*have.get("resumed_on", []), want["host"]]
                _write_json(self.out / MANIFEST, have)
        files = have.setdefault("files", {})
        if files == want["files"]:
            return
        for key, new in want["files"].items():
            if files.get(key, {}).get("sha256") != new.get("sha256"):
                self._log(f"{new.get('path')}: its text changed but not what it says (comments, layout); resuming")
        if self.writer:  # recorded as they are now (a manifest from before records the tables too)
            have["files"] = want["files"]
            _write_json(self.out / MANIFEST, have)

    # ---- chunks
    def chunk_path(self, case: str, controller: str, k: int) -> Path:
        return self.out / "chunks" / f"{case}.{controller}.{k:05d}.npz"

    def has_chunk(self, case, controller, k) -> bool:
        """Whether the chunk exists and was verified (on resume) or written by this run."""
        return self.chunk_path(case, controller, k).name in self._verified

    def write_chunk(self, case, controller, k, rows: dict):
        if self.writer:
            path = self.chunk_path(case, controller, k)
            self._record_and_write(path, rows)
            self._verified.add(path.name)

    def read_chunk(self, case, controller, k) -> dict:
        path = self.chunk_path(case, controller, k)
        try:
            with open(path, "rb") as fh, np.load(fh) as f:
                return {key: f[key] for key in f.files}
        except Exception as e:
            raise ResumeError(
                f"{path}: unreadable ({type(e).__name__}: {e}); rerun with --resume to recompute it"
            ) from None

    def chunks(self):
        """(case, controller, k, start, stop) of every chunk, in table order."""
        for case, controller in self.spec.units():
            for k, start in enumerate(range(0, case.n, self.spec.chunk)):
                yield case, controller, k, start, min(start + self.spec.chunk, case.n)

    # ---- trajectories
    def trajectory_path(self, case, controller) -> Path:
        return self.out / "trajectories" / f"{case}.{controller}.npz"

    def write_trajectories(self, case, controller, data: dict):
        if self.writer:
            self._record_and_write(self.trajectory_path(case, controller), data)

    # ---- the table
    def rows(self) -> dict:
        """Every row, from the chunks, as columns (numpy arrays; status as strings)."""
        parts = []
        for case, controller, k, start, stop in self.chunks():
            c = self.read_chunk(case.name, controller, k)
            if not np.array_equal(c["index"], np.arange(start, stop)):
                raise ResumeError(f"{self.chunk_path(case.name, controller, k)}: holds other indices than expected")
            c["case"] = np.full(stop - start, case.name)
            c["controller"] = np.full(stop - start, controller)
            c["seed"] = np.full(stop - start, self.spec.seed)
            parts.append(c)
        names = columns(self.spec)
        cols = {key: np.concatenate([p[key] for p in parts]) for key in names}
        cols.update(Summary(**{key: cols[key] for key in Summary._fields}).as_row())
        return {key: cols[key] for key in names}

    def write_table(self, rows: dict) -> Path:
        path = self.out / "rollouts.csv"
        if self.writer:
            text = table_csv(rows)
            atomic_write(path, lambda tmp: Path(tmp).write_text(text))
        return path


def _cells(key, column) -> list[str]:
    column = np.asarray(column)
    values = column.tolist()
    if key in BOOLS:
        return ["True" if v else "False" for v in values]
    if key in INTS:
        return [str(int(v)) for v in values]
    if column.dtype.kind in "US":
        return [str(v) for v in values]
    return [repr(float(v)) for v in values]  # shortest round-trip form: the csv holds the exact float64


def table_csv(rows: dict) -> str:
    """The table as csv, its columns in the order of `rows` (`Store.rows` gives `columns`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(rows))
    w.writerows(zip(*(_cells(k, v) for k, v in rows.items())))
    return buf.getvalue()


def read_table(path) -> dict:
    """rollouts.csv back as columns (floats, ints, bools, strings)."""
    with open(path, newline="") as f:
        r = csv.reader(f)
        header = next(r)
        data = list(r)
    cols = {}
    for j, key in enumerate(header):
        raw = [row[j] for row in data]
        if key in BOOLS:
            cols[key] = np.array([x == "True" for x in raw])
        elif key in INTS:
            cols[key] = np.array([int(x) for x in raw], dtype=np.int64)
        elif key in ("case", "controller", "status"):
            cols[key] = np.array(raw)
        else:
            cols[key] = np.array([float(x) for x in raw])
    return cols
