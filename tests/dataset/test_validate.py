"""validate(): a clean dataset passes; corruptions are reported with episode, feature and fix."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from flowkit.dataset import keys
from flowkit.dataset.meta import dataset_meta_path, episode_meta_path
from flowkit.dataset.validate import validate


def _set_cell(root, key, row, value):
    """Overwrite the cell of global frame ``row`` in whichever data parquet holds it, keeping the type."""
    for path in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(path)
        index = table.column("index").to_pylist()
        if row in index:
            break
    else:
        raise AssertionError(f"frame {row} not in {root}/data")
    col = table.column(key).to_pylist()
    col[index.index(row)] = value
    idx = table.schema.get_field_index(key)
    table = table.set_column(idx, table.schema.field(key), pa.array(col, type=table.schema.field(key).type))
    pq.write_table(table, path)


def test_clean_dataset_is_valid(plain_dataset):
    report = validate(plain_dataset)
    assert report.ok, report.render()
    assert "LeRobotDataset loads" in report.checks and "videos of episode 1" in report.checks


def test_contact_out_of_range_is_reported(plain_copy):
    _set_cell(plain_copy, keys.CONTACT, 8 + 2, [1.5] + [0.0] * 7)  # episode 1, frame 2
    report = validate(plain_copy, decode_videos=False)
    assert not report.ok
    [issue] = [i for i in report.issues if i.feature == keys.CONTACT]
    assert issue.episode == 1 and "episode 1 (source 'rec_b')" in issue.where
    assert "outside [0, 1]" in issue.message and "max 1.5" in issue.message and "frames [2]" in issue.message
    assert "[0, 1]" in issue.fix
    assert "observation.contact" in report.render()


def test_nan_and_mask_violations_are_reported(plain_copy):
    cf = np.zeros((8, 4, 4), dtype=np.float32)
    cf[0, 0, 0] = np.nan
    cf[7, 3, 1] = 0.25  # the last frame has no valid target, so this must be 0
    _set_cell(plain_copy, keys.CONTACT_FLOW, 7, cf.tolist())
    _set_cell(plain_copy, keys.QUERY_VISIBILITY, 0, [0.5] + [1.0] * 7)
    report = validate(plain_copy, decode_videos=False)
    messages = {(i.feature, i.message.split(" ")[1]) for i in report.issues}
    text = report.render()
    assert (keys.CONTACT_FLOW, "non-finite") in messages, text
    assert any(
        i.feature == keys.CONTACT_FLOW and "where contact_flow_valid is 0" in i.message for i in report.issues
    )
    assert any(i.feature == keys.QUERY_VISIBILITY and "not in [0, 1]" in i.message for i in report.issues)


def test_missing_feature_and_meta_are_reported(plain_copy):
    info_path = plain_copy / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"][keys.CONTACT_FLOW_VALID]
    info["features"][keys.POINTCLOUD]["dtype"] = "float64"
    info_path.write_text(json.dumps(info))
    episode_meta_path(plain_copy, 1).unlink()
    report = validate(plain_copy, decode_videos=False)
    by_feature = {i.feature: i for i in report.issues}
    assert "missing" in by_feature[keys.CONTACT_FLOW_VALID].message
    assert "dtype 'float64', expected 'float32'" in by_feature[keys.POINTCLOUD].message
    assert any("episode_000001.json" in i.where and "missing" in i.message for i in report.issues)


def test_missing_dataset_meta_and_bad_field(plain_copy, tmp_path):
    meta = json.loads(dataset_meta_path(plain_copy).read_text())
    meta["K"] = 0
    dataset_meta_path(plain_copy).write_text(json.dumps(meta))
    report = validate(plain_copy)
    [issue] = report.issues
    assert "dataset.json" in issue.where and "field K" in issue.message
    dataset_meta_path(plain_copy).unlink()
    assert "missing" in validate(plain_copy).issues[0].message
    assert "not a LeRobot dataset" in validate(tmp_path / "nothing").issues[0].message


def test_broken_video_is_reported(plain_copy):
    video = next((plain_copy / "videos" / keys.IMAGE_LEFT).rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[:200])
    report = validate(plain_copy)
    assert any(i.episode is not None and "decode" in i.message for i in report.issues), report.render()


def test_contact_and_displacement_are_checked_against_their_own_masks(plain_copy):
    # Frame 6 of episode 0 (rec_a): query 0 is not covered at t+1 = 7, so its displacement target is
    # invalid but its contact target is kept (Eq. 4 holds it while hidden).
    from flowkit.dataset.writer import episode_frame_arrays
    from tests.dataset.synthetic import make_episode

    arr = episode_frame_arrays(make_episode("rec_a", seed=0))
    assert arr[keys.CONTACT_FLOW_VALID][6, 0, 0] == 0 and arr[keys.CONTACT_VALID][6, 0, 0] == 1
    cf = arr[keys.CONTACT_FLOW][6].copy()
    cf[0, 0, 3] = 0.5  # a contact where only the contact is valid: fine
    _set_cell(plain_copy, keys.CONTACT_FLOW, 6, cf.tolist())
    assert validate(plain_copy, decode_videos=False).ok
    cf[0, 0, 1] = 0.001  # a displacement where the displacement is invalid: reported, naming its channel
    _set_cell(plain_copy, keys.CONTACT_FLOW, 6, cf.tolist())
    [issue] = validate(plain_copy, decode_videos=False).issues
    assert issue.feature == keys.CONTACT_FLOW and "in channel 1 where contact_flow_valid is 0" in issue.message
