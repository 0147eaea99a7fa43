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


def test_installed_wheel_lists_stages_and_extracts_without_the_source_tree(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    videos = tmp_path / "videos"
    write_frame_dir_episode(videos / "ep", SyntheticStereoSpec(width=96, height=72, num_frames=3, fx_px=80.0))
    # The wheel's flowkit first on the path, the dependencies from this environment; cwd outside the checkout.
    env = {**os.environ, "PYTHONPATH": str(site)}

    def flowkit(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "flowkit", *args], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=600, check=False)

    probe = ("import flowkit.etl.pipeline as p, flowkit.dataset.features as f; "
             "print(p.__file__); print(p.PIPELINES_DIR); print(f.SCHEMA_PATH)")
    where = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert where.returncode == 0, where.stderr[-2000:]
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout
    stages = flowkit("stages")
    assert stages.returncode == 0 and "tracks2d" in stages.stdout, stages.stderr[-2000:]
    run = flowkit("extract", str(videos), "--out", str(tmp_path / "ds"), "--pipeline", "stereo", "--no-dataset")
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert (tmp_path / "ds.flowkit-cache" / "episodes" / "ep" / "depth").is_dir()
