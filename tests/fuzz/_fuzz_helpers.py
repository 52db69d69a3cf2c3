"""Helpers of the fault-injection suite: CLI runs, checks of the one-line error contract,
folder snapshots and small valid inputs that the generators damage.

Every case checks the contract of the README: exit status 1, exactly one ``error:`` line
naming the offending file (or option), no traceback, no files left behind beyond the
documented ones, and the user's pre-existing files untouched.
"""

from __future__ import annotations

import hashlib
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh
from _synthetic import sphere_model
from typer.testing import CliRunner

from facefit.animation.names import ARKIT_NAMES
from facefit.cli import app
from facefit.models.linear import LinearFaceModel

runner = CliRunner()
EXPRESSIONS = list(ARKIT_NAMES[:4])
POSE_COLUMNS = "frame,scale,rotvec_x,rotvec_y,rotvec_z,translation_x,translation_y,translation_z"


# ----------------------------------------------------------------------- running
def invoke(args: list[str], *, cwd: Path | None = None, env: dict | None = None):
    """``facefit ARGS`` in-process (Typer's CliRunner), optionally in ``cwd``."""
    old = Path.cwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        return runner.invoke(app, [str(a) for a in args], env=env)
    finally:
        os.chdir(old)


def run_subprocess(args: list[str], *, cwd: Path | None = None, timeout: float = 120,
                   code: str | None = None) -> subprocess.CompletedProcess:
    """``python -m facefit.cli ARGS`` (or ``python -c CODE ARGS``) in a fresh process."""
    command = [sys.executable, "-c", code] if code else [sys.executable, "-m", "facefit.cli"]
    return subprocess.run(command + [str(a) for a in args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def assert_refused(result, *names: str, exit_code: int = 1) -> str:
    """The CliRunner ``result`` failed cleanly: ``exit_code``, no uncaught exception, one
    ``error:`` line on stderr that contains every one of ``names``. Returns that line."""
    assert not (result.exception is not None and not isinstance(result.exception, SystemExit)), \
        f"uncaught {type(result.exception).__name__}: {result.exception}\n{result.output}"
    assert result.exit_code == exit_code, result.output
    assert "Traceback" not in result.output
    lines = error_lines(result.stderr)
    assert len(lines) == 1, result.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def assert_process_refused(proc: subprocess.CompletedProcess, *names: str) -> str:
    """Like :func:`assert_refused` for a subprocess (exit 1, never a signal)."""
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr + proc.stdout
    lines = error_lines(proc.stderr)
    assert len(lines) == 1, proc.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def snapshot(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 (files) or ``"dir"``, for everything under ``folder``."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if path.is_symlink():
            out[rel] = "link:" + os.readlink(path)
        elif path.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def assert_unchanged(folder: Path, before: dict[str, str], *, allowed: tuple[str, ...] = ()):
    """Nothing under ``folder`` changed, apart from new entries under ``allowed`` prefixes."""
    after = snapshot(folder)
    for rel, digest in before.items():
        assert after.get(rel) == digest, f"{rel} was changed or removed"
    extra = [rel for rel in after if rel not in before
             and not any(rel == a or rel.startswith(a + "/") for a in allowed)]
    assert not extra, f"left behind: {extra}"


# ----------------------------------------------------------------------- inputs
def tiny_model(names=EXPRESSIONS, *, seed: int = 0, **overrides) -> LinearFaceModel:
    """The sphere 'head' of ``tests/_synthetic.py`` (162 vertices, 3 identity modes, one
    smooth bump per expression), generic (zero identity); ``overrides`` go to the model."""
    return sphere_model(names, seed=seed, identity_scale=0.0, name=f"tiny{seed}", **overrides)


def curves_csv(path: Path, weights: np.ndarray, names=EXPRESSIONS) -> Path:
    rows = [f"{POSE_COLUMNS},{','.join(names)}"]
    rows += [f"f{k:03d},1,0,0,0,0,0,0," + ",".join(repr(float(x)) for x in w)
             for k, w in enumerate(np.atleast_2d(weights))]
    path.write_text("\n".join(rows) + "\n")
    return path


def head_mesh(radius: float = 90.0) -> trimesh.Trimesh:
    """A head-sized closed mesh in mm (642 vertices)."""
    return trimesh.creation.icosphere(subdivisions=3, radius=radius)


def sfm_bytes(mean: np.ndarray, basis: np.ndarray, eigenvalues: np.ndarray,
              triangles: np.ndarray) -> bytes:
    """An eos/Surrey MorphableModel v1 file (float32 matrices, column-major)."""
    def mat(a):
        a = np.asarray(a, np.float32)
        a = a.reshape(len(a), 1) if a.ndim == 1 else a
        return struct.pack("<ii", *a.shape) + a.T.astype("<f4").tobytes()

    def tris(t):
        t = np.asarray(t, "<i4").reshape(-1, 3)
        return struct.pack("<Q", len(t)) + t.tobytes()

    empty = mat(np.zeros((0, 1))) + mat(np.zeros((0, 0))) + mat(np.zeros((0, 1))) + \
        tris(np.zeros((0, 3)))
    n = len(mean) // 3
    uv = np.zeros((n, 2))
    return (struct.pack("<I", 1) + mat(mean) + mat(basis) + mat(eigenvalues) + tris(triangles)
            + empty + struct.pack("<Q", n) + uv.astype("<f8").tobytes())
