"""Left/right stamp pairing with a constant offset: estimate, offset-corrected pairing, refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from io_fixtures import make_camera_info, make_frames

from flowkit.errors import InputError
from flowkit.io import EpisodeSpec, open_source
from flowkit.io.mcap import pair_by_stamp, write_stereo_mcap
from flowkit.io.stamps import estimate_stamp_offset, pair_stereo_stamps

W, H, FPS = 32, 24, 30.0
P_NS = 1e9 / FPS


def _mcap(tmp_path: Path, n: int, offset_s: float | np.ndarray):
    left = make_frames(n, width=W, height=H)
    right = make_frames(n, side="right", width=W, height=H)
    path = tmp_path / "rec.mcap"
    offsets = np.broadcast_to(np.asarray(offset_s, float), (n,))
    # One write per eye so that each right stamp can carry its own offset.
    frames = []
    for k in range(n):
        frames.append((10.0 + k / FPS, left[k], None))
        frames.append((10.0 + k / FPS + offsets[k], None, right[k]))
    frames.sort(key=lambda f: f[0])
    write_stereo_mcap(path, frames, left_info=make_camera_info("left", width=W, height=H),
                      right_info=make_camera_info("right", width=W, height=H))
    return EpisodeSpec(name="rec", path=path, kind="mcap", files=(path,)), left, right


def test_40ms_offset_at_30fps_pairs_every_frame_and_reports_it(tmp_path: Path) -> None:
    n = 12
    spec, left, right = _mcap(tmp_path, n, 0.040)
    # What raw nearest-stamp pairing does: left k with right k-1 (6.7 ms away) -- all wrong.
    raw = pair_by_stamp([round(k * P_NS) for k in range(n)], [round(k * P_NS + 4e7) for k in range(n)], P_NS / 2)
    assert all(r == li - 1 for li, r in raw.pairs)
    src = open_source(spec)
    assert src.stamp_offset_s == pytest.approx(0.040, abs=1e-6)
    assert len(src) == n and src.unpaired_left == src.unpaired_right == 0
    for f in src.frames():
        assert np.array_equal(f.left, left[f.index]) and np.array_equal(f.right, right[f.index])
    [warning] = src.warnings
    assert "rec.mcap" in warning and "trail" in warning and "40.0 ms" in warning and "1.20 frame periods" in warning
    # The offset is part of the fingerprint: re-pairing differently must not reuse cached frames.
    assert src.fingerprint() != open_source(spec, stamp_offset_s=0.0).fingerprint()


def test_offset_near_half_a_period_is_refused_with_the_fix(tmp_path: Path) -> None:
    spec, _, right = _mcap(tmp_path, 10, 0.016)  # 16 ms of a 33.3 ms period
    with pytest.raises(InputError) as err:
        open_source(spec)
    msg = str(err.value)
    for part in ("rec.mcap", "/stereo/left/image_raw", "/stereo/right/image_raw", "+16.0 ms", "half a period",
                 "--stamp-offset", "--stamp-tolerance", "re-record"):
        assert part in msg, part
    # The fix in the message works: with the offset given, every frame pairs with its partner.
    src = open_source(spec, stamp_offset_s=0.016)
    assert len(src) == 10 and all(np.array_equal(f.right, right[f.index]) for f in src.frames())


def test_jittery_offsets_are_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    spec, _, _ = _mcap(tmp_path, 24, rng.uniform(-0.014, 0.014, 24))
    with pytest.raises(InputError, match=r"rec\.mcap .*jitter by .* ms"):
        open_source(spec)


def test_estimate_unit_cases() -> None:
    left = [round(k * P_NS) for k in range(20)]
    # Right stamps leading by 45 ms (1.35 periods): the whole-period part is recovered too.
    est = estimate_stamp_offset(left, [t - 45_000_000 for t in left], period_ns=P_NS)
    assert est.offset_ns == pytest.approx(-45e6, abs=1) and est.ambiguous is None
    # Small jitter around a 5 ms offset: estimated to within the jitter, and not ambiguous.
    rng = np.random.default_rng(1)
    jittered = [t + 5_000_000 + int(rng.normal(0, 5e5)) for t in left]
    est = estimate_stamp_offset(left, jittered, period_ns=P_NS)
    assert est.offset_ns == pytest.approx(5e6, abs=5e5) and est.jitter_ns < 1.5e6
    # Right misses its first frame: a whole-period shift pairs no more frames, so the small offset stays.
    est = estimate_stamp_offset(left, left[1:], period_ns=P_NS)
    assert est.offset_ns == pytest.approx(0.0, abs=1)


def test_explicit_offset_and_validation() -> None:
    left = [round(k * P_NS) for k in range(6)]
    right = [t + 40_000_000 for t in left]
    kw = {"path": Path("x.mcap"), "left_topic": "/l", "right_topic": "/r"}
    given = pair_stereo_stamps(left, right, stamp_offset_s=0.040, **kw)
    assert given.pairs == tuple((k, k) for k in range(6)) and not given.offset_estimated and given.warnings == ()
    # A wrong explicit offset is obeyed (it is the user's choice): left k pairs with right k-1.
    wrong = pair_stereo_stamps(left, right, stamp_offset_s=0.0, **kw)
    assert wrong.pairs == tuple((k, k - 1) for k in range(1, 6))
    with pytest.raises(InputError, match="stamp_offset_s must be a finite number"):
        pair_stereo_stamps(left, right, stamp_offset_s=float("nan"), **kw)
