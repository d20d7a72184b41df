"""The run folder: its layout, the inputs it was made for, and the lock against two writers.

    RUN/config.toml      the resolved configuration
    RUN/inputs.json      each shape: name, source path, checksum, kind, counts; normalization;
                         under "augment", the unlabelled shapes stages I and II also learn from;
                         under "frames", each shape's similarity into the generators' frame
                         (rigid pre-alignment, gencorres/prealign.py), "align" how
    RUN/augment/         the synthetic shapes of `fit --augment N` (NAME.ply)
    RUN/stage1/          samples/NAME.npz, checkpoint.pt, loss.csv, latents.npz, report.json
    RUN/stageK/made_from.json   (K = 2, 3) the digest of stage K-1 that stage K was made
                         from (``Run.stale``: a stage made from an upstream that has changed
                         since is made again, never published as if it were current)
    RUN/check/           report.json, refine.csv: the outputs' maps between a few shapes
                         each, and the shapes whose maps disagree with the collection
                         (`gencorres check`; ``Run.check_report``)
    RUN/.lock            the pid of the command writing the folder
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from gencorres.errors import GencorresError
from gencorres.fsutil import write_json
from gencorres.io import Normalization, Shape, fit_normalization, read_shape

log = logging.getLogger("gencorres")
MADE_FROM = "made_from.json"


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Run:
    def __init__(self, path):
        self.path = Path(path)
        self._outputs_digest = None  # (the outputs' file state, its hash): outputs_digest

    @property
    def inputs_file(self) -> Path:
        return self.path / "inputs.json"

    def stage(self, k: int) -> Path:
        return self.path / f"stage{k}"

    def exists(self) -> bool:
        return self.inputs_file.is_file()

    def inputs(self) -> dict:
        if not self.exists():
            raise GencorresError(f"{self.path} is not a gencorres run (no inputs.json); "
                                 "make one with `gencorres fit SCANS --out RUN`")
        try:
            return json.loads(self.inputs_file.read_text())
        except ValueError as exc:
            raise GencorresError(f"{self.inputs_file}: unreadable ({exc})")

    def normalization(self, name: str | None = None) -> Normalization:
        """The similarity from a shape's input frame into the generators' frame: the
        shape's own where the run aligned its shapes (``frames``), else the collection's.
        Without ``name``, the run's own frame (the reference shape's; the collection's
        before alignment)."""
        return _normalization(self.inputs(), name)

    def normalizations(self) -> dict:
        """{name: Normalization} for every input and augmentation shape."""
        info = self.inputs()
        return {e["name"]: _normalization(info, e["name"])
                for e in info["shapes"] + info.get("augment", [])}

    def set_frames(self, frames: dict, info: dict):
        """Record each shape's similarity into the generators' frame ({name:
        Normalization}) and how they were found (prealign.ensure)."""
        data = self.inputs()
        data["frames"] = {n: f.to_dict() for n, f in frames.items()}
        data["align"] = info
        write_json(self.inputs_file, data)

    def names(self) -> list[str]:
        """The input shapes' names, in the run's order (the shapes with outputs)."""
        return [s["name"] for s in self.inputs()["shapes"]]

    def augment_names(self) -> list[str]:
        """The augmentation shapes' names (`fit --augment`): stepping stones that stages I
        and II learn from, with no outputs of their own."""
        return [s["name"] for s in self.inputs().get("augment", [])]

    def training_names(self) -> list[str]:
        """What stage I learns from: the inputs, then the augmentation shapes."""
        return self.names() + self.augment_names()

    def stage_report(self, k: int) -> dict | None:
        """Stage k's report.json if the stage is finished (stages I and III also write
        done.json last), else None."""
        st = self.stage(k)
        p = st / "report.json"
        if p.is_file() and (k == 2 or (st / "done.json").is_file()):
            return json.loads(p.read_text())
        return None

    def digest(self, k: int) -> str | None:
        """Stage k's outputs in one hash, None while the stage is not finished: stage I's
        done.json (it holds a hash of the model's weights), stage II's template and fits, and
        the fits made again from the maps (their
        arrays: an .npz file also holds the time it was written, and a repeated `register`
        rewrites none of them)."""
        if self.stage_report(k) is None:
            return None
        st = self.stage(k)
        h = hashlib.sha256()
        if k != 2:
            h.update((st / "done.json").read_bytes())
            return h.hexdigest()
        for p in [st / "template.npz", *sorted((st / "fits").glob("*.npz")),
                  *sorted((st / "mapped").glob("*.npz"))]:
            h.update(p.name.encode())
            with np.load(p) as z:
                for key in sorted(z.files):
                    h.update(key.encode())
                    h.update(np.ascontiguousarray(z[key]).tobytes())
        return h.hexdigest()

    def record_upstream(self, k: int):
        """Stage k (2 or 3) starts: note the digest of stage k - 1 it is made from, once (a
        resumed stage keeps what it started from)."""
        p = self.stage(k) / MADE_FROM
        if not p.is_file():
            write_json(p, {"stage": k - 1, "digest": self.digest(k - 1)})

    def stale(self, k: int) -> str | None:
        """Why stage k (2 or 3) no longer belongs to stage k - 1, in words (None where it
        does, where it has not started, and for runs made before gencorres recorded it):
        stage k - 1 was made again since (`implicit --force`, a fit of stage II redone),
        or is unfinished (made again and stopped)."""
        from gencorres.progress import ROMAN

        p = self.stage(k) / MADE_FROM
        if k < 2 or not p.is_file():
            return None
        was = json.loads(p.read_text()).get("digest")
        now = self.digest(k - 1)
        if now == was:
            return None
        up, me = ROMAN.get(k - 1, k - 1), ROMAN.get(k, k)
        if now is None:
            return (f"stage {up} is being made again, so stage {me} (made from the last one) "
                    "is out of date")
        return f"stage {me} was made from an earlier stage {up}"

    def failed(self) -> dict:
        """{name: [what its stage II fit failed, in words]} for the shapes whose template fit
        failed the quality test even after every hypothesis: their maps are not to be
        trusted. Empty before stage II has finished, and for runs made before gencorres
        0.3 (their quality test failed most good fits: its verdicts are not used)."""
        r = self.stage_report(2) or {}
        return dict(r.get("failed", {}))

    def outputs_digest(self) -> str | None:
        """One hash of the published outputs (RUN/shapes/*.ply, RUN/maps/*.txt, names and
        bytes): what a check was made for. None before the fit has published any. (Not a
        stage's ``digest``: stage III's done.json is the same for every generator.) Hashed
        once per state of the files (names, sizes, times and inodes: a file published
        again is a new inode), however often a command asks."""
        files = sorted((self.path / "shapes").glob("*.ply")) + sorted(
            (self.path / "maps").glob("*.txt"))
        if not (self.path / "report.json").is_file() or not files:
            return None
        state = tuple((p.parent.name, p.name, st.st_size, st.st_mtime_ns, st.st_ino)
                      for p in files for st in [p.stat()])
        if self._outputs_digest is not None and self._outputs_digest[0] == state:
            return self._outputs_digest[1]
        h = hashlib.sha256()
        for p in files:
            h.update(f"{p.parent.name}/{p.name}".encode())
            h.update(p.read_bytes())
        self._outputs_digest = (state, h.hexdigest())
        return self._outputs_digest[1]

    def check_report(self) -> dict | None:
        """RUN/check/report.json (`gencorres check`) where it checked the outputs the run
        has now, else None (not made, or made for outputs that have been made again)."""
        p = self.path / "check" / "report.json"
        if not p.is_file():
            return None
        r = json.loads(p.read_text())
        now = self.outputs_digest()
        return r if now is not None and r.get("outputs_digest") == now else None

    def disagreeing(self) -> dict:
        """{name: its median disagreement} of the shapes whose maps the current check
        found to disagree with the collection: fits wrong in silence, to be trusted no
        more than failed ones (empty where there is no current check)."""
        return dict((self.check_report() or {}).get("disagreeing", {}))

    def _continue_hint(self) -> str:
        return f"continue the fit with `gencorres fit SCANS --out {self.path} --resume`"

    def require_stage(self, k: int):
        """Refuse to go on before stage k is finished, saying how to finish it."""
        from gencorres.progress import ROMAN

        if self.stage_report(k) is None:
            raise GencorresError(f"{self.path}: stage {ROMAN.get(k, k)} is not finished; "
                                 f"{self._continue_hint()}")

    def require_finished(self):
        """Refuse a run whose fit has not published its outputs, saying what to do."""
        self.inputs()
        if not (self.path / "report.json").is_file() or not (self.path / "shapes").is_dir():
            raise GencorresError(f"{self.path}: the fit is not finished (no RUN/report.json "
                                 f"yet); {self._continue_hint()}")
        why = self.stale(2) or self.stale(3)
        if why:  # the outputs are a whole earlier fit: say so, every time they are read
            log.warning("%s: %s; RUN/shapes and RUN/maps are still the earlier fit's until "
                        "`gencorres fit SCANS --out %s` makes the stages after it again",
                        self.path, why, self.path)

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r})"

    def report(self) -> dict:
        """RUN/report.json: which stage the outputs come from, minutes, Chamfer per stage."""
        p = self.path / "report.json"
        if not p.is_file():
            raise GencorresError(f"{self.path}: no report.json yet (the fit is not finished)")
        return json.loads(p.read_text())

    def template_name(self) -> str:
        """The input whose mesh is the template (after stage II's choice)."""
        p = self.stage(2) / "template.json"
        if not p.is_file():
            raise GencorresError(f"{self.path}: no template chosen yet (stage II not run); "
                                 f"{self._continue_hint()}")
        return json.loads(p.read_text())["source"]

    def generated(self, name: str):
        """The final generated mesh of an input, in template topology and the input frame:
        (V (n_t, 3), F (m_t, 3))."""
        p = self.path / "shapes" / f"{name}.ply"
        if name not in self.names():
            raise GencorresError(f"{name!r} is not a shape of {self.path}")
        if not p.is_file():
            raise GencorresError(f"{self.path}: no RUN/shapes/{name}.ply (the fit is not "
                                 "finished)")
        mesh = read_shape(p)
        return mesh.V, mesh.F

    def vertex_map(self, name: str):
        """For each vertex of input ``name``, its template vertex: (n,) int64."""
        from gencorres.io import read_map

        p = self.path / "maps" / f"{name}.txt"
        if not p.is_file():
            raise GencorresError(f"{self.path}: no RUN/maps/{name}.txt (the fit is not "
                                 "finished)")
        return read_map(p)

    def input_shape(self, name: str) -> Shape:
        """Input ``name`` re-read from its source, unchecked (``load_shapes`` checks the
        checksums)."""
        entry = next(e for e in self.inputs()["shapes"] if e["name"] == name)
        return read_shape(entry["source"], name)

    def load_shapes(self, augment: bool = False, only=None) -> list[Shape]:
        """The input shapes (and, with ``augment``, the augmentation shapes after them),
        re-read from their sources and checked against the checksums; with ``only`` (a set
        of names), just those."""
        shapes = []
        info = self.inputs()
        for entry in info["shapes"] + (info.get("augment", []) if augment else []):
            if only is not None and entry["name"] not in only:
                continue
            src = Path(entry["source"])
            if not src.is_file() or sha256(src) != entry["sha256"]:
                raise GencorresError(f"{src}: the input changed or disappeared since the run "
                                     "started; start a new run")
            shapes.append(read_shape(src, entry["name"]))
        return shapes

    def initialize(self, shapes: list[Shape], force: bool = False):
        """Write inputs.json for a new run, or check that an existing run was made for the
        same inputs (several processes: rank 0 does it, the others wait)."""
        from gencorres import distributed

        if distributed.is_main():
            self._initialize(shapes, force)
        distributed.barrier()

    def _initialize(self, shapes: list[Shape], force: bool):
        entries = [_entry(s) for s in shapes]
        if self.exists():
            old = self.inputs()
            same = [(e["name"], e["sha256"]) for e in old["shapes"]] == [
                (e["name"], e["sha256"]) for e in entries]
            if not same and not force:
                raise GencorresError(f"{self.path} is a run made for other inputs; choose "
                                     "another --out (or --force to start it over)")
            if same:
                return
        elif self.path.exists() and any(self.path.iterdir()) and not force:
            raise GencorresError(f"{self.path} is not empty and is not a gencorres run; "
                                 "choose another --out (or --force)")
        norm = fit_normalization(shapes)
        write_json(self.inputs_file, {"shapes": entries, "normalization": norm.to_dict()})

    def set_augment(self, shapes: list[Shape], made: dict):
        """Record the augmentation shapes (files already written) and how they were made."""
        info = self.inputs()
        info["augment"] = [_entry(s) for s in shapes]
        info["augment_made"] = made
        write_json(self.inputs_file, info)

    @contextlib.contextmanager
    def lock(self):
        """Refuse a second writer on the same run folder; a stale lock (dead pid) is taken.
        Several processes of one torchrun launch are one writer: rank 0 holds the lock."""
        from gencorres import distributed

        if not distributed.is_main():
            yield
            return
        self.path.mkdir(parents=True, exist_ok=True)
        lock = self.path / ".lock"
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and _alive(pid):
                raise GencorresError(f"{self.path} is in use by another gencorres process "
                                     f"(pid {pid}); wait for it or stop it")
            lock.unlink(missing_ok=True)
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        try:
            yield
        finally:
            lock.unlink(missing_ok=True)


def _normalization(info: dict, name: str | None) -> Normalization:
    frames = info.get("frames", {})
    if name is None:
        name = info.get("align", {}).get("reference")
    if name is not None and name in frames:
        return Normalization.from_dict(frames[name])
    return Normalization.from_dict(info["normalization"])


def _entry(s: Shape) -> dict:
    return {"name": s.name, "source": str(Path(s.path).resolve()), "sha256": sha256(s.path),
            "kind": s.kind, "vertices": int(len(s.V)),
            "faces": 0 if s.F is None else int(len(s.F))}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
