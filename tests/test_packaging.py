"""A built wheel works without the source tree: the pipelines and schemas travel inside it (issue 16 §1)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "flowkit", "pipelines", "schemas")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """flowkit's wheel, built offline from a copy of the sources (the checkout stays clean)."""
    work = tmp_path_factory.mktemp("wheel")
    src = work / "src"
    src.mkdir()
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
        else:
            shutil.copy2(p, src / name)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(work / "dist"), str(src)], capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (whl,) = sorted((work / "dist").glob("flowkit-*.whl"))
    return whl


def test_wheel_carries_the_pipelines_and_schemas(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("flowkit/_data/pipelines/default.yaml", "flowkit/_data/pipelines/stereo.yaml",
                 "flowkit/_data/pipelines/train/cpu_small.yaml", "flowkit/_data/schemas/dataset.schema.json",
                 "flowkit/_data/schemas/prompts.schema.json", "flowkit/__main__.py"):
        assert name in names, f"{name} is not in {wheel.name}"


def _fresh_venv(root: Path) -> Path:
    """A new virtual environment whose only flowkit is what pip installs into it.

    Its dependencies come from this environment's site-packages through a ``.pth`` file: paths a ``.pth`` adds
    are not site directories, so this environment's own ``.pth`` files (the editable flowkit of the checkout)
    are not processed there, and nothing needs the network.
    """
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
    py = venv / "bin" / "python"
    site_dir = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   check=True, capture_output=True, text=True, timeout=60).stdout.strip())
    deps = [p for p in map(Path, sys.path) if p.name == "site-packages" and p.is_dir()]
    (site_dir / "_flowkit_test_dependencies.pth").write_text("".join(f"{p}\n" for p in deps))
    return venv


def test_wheel_installed_in_a_fresh_venv_lists_stages_and_extracts(wheel, tmp_path):
    venv = _fresh_venv(tmp_path)
    py = venv / "bin" / "python"
    pip = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                         capture_output=True, text=True, timeout=600, check=False)
    assert pip.returncode == 0, pip.stdout[-2000:] + pip.stderr[-2000:]
    videos = tmp_path / "videos"
    write_frame_dir_episode(videos / "ep", SyntheticStereoSpec(width=96, height=72, num_frames=3, fx_px=80.0))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(*cmd: str) -> subprocess.CompletedProcess:
        return subprocess.run(list(cmd), cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
                              check=False)

    probe = ("import flowkit, flowkit.etl.pipeline as p, flowkit.dataset.features as f; "
             "print(flowkit.__file__); print(p.PIPELINES_DIR); print(f.SCHEMA_PATH)")
    where = run(str(py), "-c", probe)
    assert where.returncode == 0, where.stderr[-2000:]
    installed = Path(where.stdout.split()[0]).parents[1]
    assert installed.is_relative_to(venv), where.stdout  # the wheel's copy, not the checkout's
    assert all(Path(line).is_relative_to(venv) for line in where.stdout.split()), where.stdout
    stages = run(str(venv / "bin" / "flowkit"), "stages")  # the wheel's console script
    assert stages.returncode == 0 and "tracks2d" in stages.stdout, stages.stderr[-2000:]
    version = run(str(py), "-m", "flowkit", "--version")
    assert version.returncode == 0 and "0.1.0" in version.stdout, version.stderr[-2000:]
    out = run(str(venv / "bin" / "flowkit"), "extract", str(videos), "--out", str(tmp_path / "ds"),
              "--pipeline", "stereo", "--no-dataset")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert (tmp_path / "ds.flowkit-cache" / "episodes" / "ep" / "depth").is_dir()
