"""The rerun view of a dataset episode is written headless to an .rrd with the expected entities."""

from __future__ import annotations

import numpy as np
import rerun as rr

from flowkit.dataset import keys
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.viz.dataset import contact_colors, log_dataset_episode


def test_rrd_written_with_entities(plain_dataset, tmp_path):
    path = tmp_path / "ep1.rrd"
    rec = rr.RecordingStream("flowkit_test_dataset")
    log_dataset_episode(plain_dataset, 1, recording=rec, save_path=path)
    assert path.is_file() and path.stat().st_size > 10_000

    recording = rr.dataframe.load_recording(str(path))
    entities = {c.entity_path for c in recording.schema().component_columns()}
    for entity in (
        "/cameras/left/image",
        "/cameras/right/image",
        "/world/object/pointcloud",
        "/world/object/queries",
        "/world/object/contact_flow",
        "/world/tools/tool0/jaw",
        "/plots/contact",
    ):
        assert entity in entities, entity

    # frame 0's arrows are exactly the valid targets of episode 1, frame 0
    valid = episode_arrays(load_dataset(plain_dataset), 1, [keys.CONTACT_FLOW_VALID])[keys.CONTACT_FLOW_VALID]
    table = recording.view(index="frame", contents="/world/object/contact_flow").select().read_all()
    frames = table.column("frame").to_pylist()
    vectors = table.column("/world/object/contact_flow:Arrows3D:vectors").to_pylist()
    assert len(vectors[frames.index(0)]) == int(valid[0].sum())
    assert len(vectors[frames.index(7)]) == 0  # nothing lies beyond the last frame


def test_contact_colors_blue_to_red():
    c = contact_colors(np.array([0.0, 1.0, 2.0]))
    assert c.dtype == np.uint8
    assert c[0, 2] > c[0, 0] and c[1, 0] > c[1, 2]
    np.testing.assert_array_equal(c[1], c[2])  # clipped
