"""meta/stats.json: sorted keys, so that equal datasets are byte-identical whatever the hash seed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from flowkit.dataset.meta import LEROBOT_STATS_PATH, sort_stats_json

REPO = Path(__file__).resolve().parents[2]
_WRITE = (
    "import sys; from pathlib import Path; from flowkit.dataset.config import DatasetWriterConfig; "
    "from flowkit.dataset.writer import write_dataset; from tests.dataset.synthetic import make_episode; "
    "write_dataset(Path(sys.argv[1]), 'flowkit/test', [make_episode('rec_a', seed=0)], "
    "DatasetWriterConfig(parallel_encoding=False))"
)


def test_stats_json_is_the_same_bytes_under_different_hash_seeds(tmp_path: Path) -> None:
    """LeRobot aggregates stats over a set of feature names: the key order followed PYTHONHASHSEED."""
    texts = []
    for seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        subprocess.run([sys.executable, "-c", _WRITE, str(tmp_path / f"ds{seed}")], check=True, env=env, cwd=REPO)
        texts.append((tmp_path / f"ds{seed}" / LEROBOT_STATS_PATH).read_text())
    assert texts[0] == texts[1]
    stats = json.loads(texts[0])
    assert list(stats) == sorted(stats) and len(stats) > 5
    assert all(list(v) == sorted(v) for v in stats.values() if isinstance(v, dict))


def test_sort_stats_json_keeps_values_and_skips_a_missing_file(tmp_path: Path) -> None:
    sort_stats_json(tmp_path)  # nothing finalized yet: nothing to do
    assert not (tmp_path / "meta").exists()
    path = tmp_path / LEROBOT_STATS_PATH
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"b": {"max": [1.5], "min": [0.25]}, "a": {"mean": [float("nan")]}}, indent=4))
    sort_stats_json(tmp_path)
    assert path.read_text() == '{\n    "a": {\n        "mean": [\n            NaN\n        ]\n    },\n    "b": {\n' \
        '        "max": [\n            1.5\n        ],\n        "min": [\n            0.25\n        ]\n    }\n}'


def test_corrupt_lerobot_json_is_an_input_error_naming_the_file(plain_dataset: Path, tmp_path: Path) -> None:
    """A truncated meta/info.json used to reach LeRobot's json.load: a JSONDecodeError naming no file."""
    import shutil

    import pytest

    from flowkit.dataset.meta import check_lerobot_meta
    from flowkit.errors import InputError
    from flowkit.train.data import load_frame_table

    root = tmp_path / "ds"
    shutil.copytree(plain_dataset, root)
    check_lerobot_meta(root)  # intact: fine
    info = root / "meta" / "info.json"
    info.write_text(info.read_text()[:40])
    with pytest.raises(InputError, match=rf"{info}: corrupt JSON .*restore the file from a copy"):
        check_lerobot_meta(root)
    with pytest.raises(InputError, match=rf"{info}: corrupt JSON"):
        load_frame_table(root)  # flowkit train's reader checks first
