"""Pairing left and right messages of a stamped stereo recording (MCAP, ROS 1 bag, ROS 2 bag).

Each eye's images arrive as a list of header stamps. The two cameras' stamps may differ by a constant
offset (one driver stamps at exposure, the other at readout; clocks of two machines): pairing on raw
stamps then matches every left frame with the right frame *nearest* in stamp, which is the wrong one as
soon as the offset exceeds half a frame period (a 40 ms offset at 30 fps pairs left k with right k-1).

:func:`pair_stereo_stamps` therefore first estimates the constant offset, then pairs on offset-corrected
stamps:

1. the offset's phase (the offset modulo one frame period P) is the circular median of the nearest
   right-minus-left stamp differences; their robust spread is the jitter;
2. the whole-period part is chosen among ``phase + m P`` (|m| <= ``MAX_PERIOD_SHIFT``): the candidate that
   pairs the most frames wins; a candidate other than the smallest offset must pair strictly more frames
   than it (a one-frame boundary difference in favour of the smallest offset keeps it);
3. pairing is refused (:class:`~flowkit.errors.InputError`) when it is ambiguous: the phase lies within
   ``HALF_PERIOD_MARGIN`` of half a period (each right frame is about equally close to two left frames),
   the jitter is too large for any constant offset to hold, or two candidates tie.

An explicit ``stamp_offset_s`` skips the estimate. :class:`StampedStereoSource` is the source base the
MCAP and ROS bag readers share: pairing, frame rate, and streaming decoded pairs.
"""

from __future__ import annotations

import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flowkit.errors import InputError
from flowkit.io.source import StereoFrame, StereoSource

if TYPE_CHECKING:
    from flowkit.calib.ros import CameraInfoFields
    from flowkit.calib.stereo import StereoCalibration

MAX_PERIOD_SHIFT = 3
"""Whole frame periods the estimated offset may add to its phase, each way."""
HALF_PERIOD_MARGIN = 0.1
"""Refuse when the offset's phase is within this fraction of a period of half a period."""
JITTER_FRACTION = 1 / 6
"""Refuse when the robust spread (1.4826 MAD) of the stamp differences exceeds this fraction of a period."""
REPORT_FRACTION = 0.1
"""Warn about the offset when it exceeds this fraction of a period (smaller offsets are only recorded)."""


def median_period_ns(*stamps_ns: list[int]) -> float | None:
    """Median positive difference between consecutive sorted stamps of each list; None without any."""
    diffs: list[int] = []
    for stamps in stamps_ns:
        s = sorted(stamps)
        diffs.extend(b - a for a, b in itertools.pairwise(s) if b > a)
    return float(np.median(diffs)) if diffs else None


@dataclass(frozen=True, kw_only=True)
class StampPairing:
    """Result of :func:`pair_by_stamp`: ``pairs`` of (left, right) message ordinals, sorted by left stamp,
    and the ordinals of the left and right messages that found no partner."""

    pairs: tuple[tuple[int, int], ...]
    unpaired_left: tuple[int, ...]
    unpaired_right: tuple[int, ...]


def pair_by_stamp(left_ns: list[int], right_ns: list[int], tolerance_ns: float) -> StampPairing:
    """Pair left and right messages whose stamps differ by at most ``tolerance_ns``.

    ``left_ns``/``right_ns``: header stamps (ns) indexed by message ordinal, in any order. Walks both lists
    in stamp order and pairs the closest candidates; each message is used at most once.
    """
    lo = sorted(range(len(left_ns)), key=lambda i: (left_ns[i], i))
    ro = sorted(range(len(right_ns)), key=lambda i: (right_ns[i], i))
    pairs: list[tuple[int, int]] = []
    un_l: list[int] = []
    un_r: list[int] = []
    a = b = 0
    while a < len(lo) and b < len(ro):
        tl, tr = left_ns[lo[a]], right_ns[ro[b]]
        if abs(tl - tr) <= tolerance_ns:
            # Prefer a strictly closer partner for either side before committing.
            if b + 1 < len(ro) and abs(right_ns[ro[b + 1]] - tl) < abs(tr - tl):
                un_r.append(ro[b])
                b += 1
                continue
            if a + 1 < len(lo) and abs(left_ns[lo[a + 1]] - tr) < abs(tl - tr):
                un_l.append(lo[a])
                a += 1
                continue
            pairs.append((lo[a], ro[b]))
            a += 1
            b += 1
        elif tl < tr:
            un_l.append(lo[a])
            a += 1
        else:
            un_r.append(ro[b])
            b += 1
    un_l.extend(lo[a:])
    un_r.extend(ro[b:])
    return StampPairing(
        pairs=tuple(pairs), unpaired_left=tuple(sorted(un_l)), unpaired_right=tuple(sorted(un_r))
    )


@dataclass(frozen=True, kw_only=True)
class StampOffsetEstimate:
    """The constant right-minus-left stamp offset of a recording, as :func:`estimate_stamp_offset` found it.

    ``offset_ns``: the chosen offset (right stamp - left stamp of the same stereo frame), ns; None when
    pairing is ambiguous. ``phase_ns``: the offset modulo the period, in (-P/2, P/2]. ``jitter_ns``:
    robust spread (1.4826 MAD) of the stamp differences around the phase. ``period_ns``: the median frame
    period P. ``pairs_by_offset``: frames each candidate offset pairs. ``ambiguous``: why the pairing is
    ambiguous (a sentence), else None.
    """

    offset_ns: float | None
    phase_ns: float
    jitter_ns: float
    period_ns: float
    pairs_by_offset: tuple[tuple[float, int], ...]
    ambiguous: str | None


def _nearest_differences(left_ns: list[int], right_ns: list[int]) -> np.ndarray:
    """For each left stamp, the right stamp nearest to it minus the left stamp (ns)."""
    r = np.sort(np.asarray(right_ns, dtype=np.int64))
    lft = np.asarray(left_ns, dtype=np.int64)
    j = np.clip(np.searchsorted(r, lft), 1, len(r) - 1) if len(r) > 1 else np.zeros(len(lft), np.int64)
    before, after = r[j - 1] if len(r) > 1 else r[j], r[j]
    d_before, d_after = before - lft, after - lft
    return np.where(np.abs(d_before) <= np.abs(d_after), d_before, d_after).astype(np.float64)


def estimate_stamp_offset(
    left_ns: list[int], right_ns: list[int], *, period_ns: float, tolerance_ns: float | None = None
) -> StampOffsetEstimate:
    """Estimate the constant right-minus-left stamp offset (see the module docstring for the method).

    ``period_ns``: the median frame period P (> 0). ``tolerance_ns``: pairing tolerance on corrected
    stamps used to count each candidate's pairs (default P/2). Pure: no file is read.
    """
    period = float(period_ns)
    tol = period / 2 if tolerance_ns is None else float(tolerance_ns)
    d = _nearest_differences(left_ns, right_ns)
    # Circular median: rotate so that the circular mean sits at 0, then take the ordinary median there.
    angles = 2 * np.pi * d / period
    mean_angle = float(np.angle(np.mean(np.exp(1j * angles))))
    centre = mean_angle * period / (2 * np.pi)
    wrapped = (d - centre + period / 2) % period - period / 2
    phase = centre + float(np.median(wrapped))
    phase = (phase + period / 2) % period - period / 2
    residual = (d - phase + period / 2) % period - period / 2
    jitter = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))

    candidates = sorted((phase + m * period for m in range(-MAX_PERIOD_SHIFT, MAX_PERIOD_SHIFT + 1)), key=abs)
    right_arr = np.asarray(right_ns, dtype=np.int64)
    counts = []
    for off in candidates:
        corrected = (right_arr - round(off)).tolist()
        counts.append(len(pair_by_stamp(left_ns, corrected, tol).pairs))
    table = tuple(zip(candidates, counts))

    ambiguous = None
    margin = period / 2 - abs(phase)
    if jitter > JITTER_FRACTION * period:
        ambiguous = (
            f"the right-minus-left stamp differences jitter by {jitter / 1e6:.1f} ms (robust spread), more "
            f"than {JITTER_FRACTION * 100:.0f}% of the {period / 1e6:.1f} ms frame period: no constant offset "
            f"pairs the frames reliably"
        )
    elif margin < HALF_PERIOD_MARGIN * period:
        ambiguous = (
            f"the stamps differ by {phase / 1e6:+.1f} ms modulo the {period / 1e6:.1f} ms frame period, about "
            f"half a period: each right frame is about as close to two left frames"
        )
    best = max(counts)
    # The smallest offset wins unless another candidate pairs strictly more frames.
    chosen = 0 if counts[0] == best else counts.index(best)
    if ambiguous is None and chosen != 0 and counts.count(best) > 1:
        tied = [f"{c / 1e6:+.1f} ms" for c, n in table if n == best]
        ambiguous = f"offsets {', '.join(tied)} each pair {best} frames"
    return StampOffsetEstimate(
        offset_ns=None if ambiguous else candidates[chosen],
        phase_ns=phase,
        jitter_ns=jitter,
        period_ns=period,
        pairs_by_offset=table,
        ambiguous=ambiguous,
    )


def check_stamps(
    path: Path, stamps: dict[str, list[int]], log_times: dict[str, list[int]], warnings: list[str]
) -> None:
    """Refuse an empty topic; fall back to log times (with a warning) for a topic whose stamps are all 0.

    ``stamps``/``log_times``: per topic, ns by message ordinal; ``stamps`` is updated in place.
    """
    for topic, topic_stamps in stamps.items():
        if not log_times[topic]:
            raise InputError(f"{path}:{topic}: topic holds no messages; choose another topic")
        if not any(topic_stamps):
            stamps[topic] = list(log_times[topic])
            warnings.append(f"{path}:{topic}: all header stamps are zero; pairing by log time instead")


@dataclass(frozen=True, kw_only=True)
class StereoStampPairing:
    """What :func:`pair_stereo_stamps` decided: ``pairs`` (left, right ordinals), the unpaired counts,
    ``offset_s`` (right stamp - left stamp, seconds, estimated or given), ``offset_estimated``,
    ``tolerance_s`` used on corrected stamps, and ``warnings`` for the user."""

    pairs: tuple[tuple[int, int], ...]
    unpaired_left: int
    unpaired_right: int
    offset_s: float
    offset_estimated: bool
    tolerance_s: float
    warnings: tuple[str, ...]


def pair_stereo_stamps(
    left_ns: list[int],
    right_ns: list[int],
    *,
    path: Path,
    left_topic: str,
    right_topic: str,
    stamp_tolerance_s: float | None = None,
    stamp_offset_s: float | None = None,
) -> StereoStampPairing:
    """Pair the two eyes of a recording on offset-corrected header stamps (module docstring).

    ``stamp_tolerance_s``: largest |corrected right stamp - left stamp| of a pair (default: half the
    median frame period). ``stamp_offset_s``: the known right-minus-left offset (None: estimated).
    ``path``/topics name the recording in errors. Raises :class:`InputError` when the options are invalid,
    when pairing is ambiguous, or when no frame pairs.
    """
    where = f"{path} ({left_topic} / {right_topic})"
    for name, value in (("stamp_tolerance_s", stamp_tolerance_s), ("stamp_offset_s", stamp_offset_s)):
        if value is not None and not math.isfinite(value):
            raise InputError(f"{path}: {name} must be a finite number of seconds, got {value}")
    if stamp_tolerance_s is not None and stamp_tolerance_s < 0:
        raise InputError(
            f"{path}: stamp_tolerance_s must be a non-negative number of seconds, got {stamp_tolerance_s}"
        )
    period = median_period_ns(left_ns, right_ns)
    if stamp_tolerance_s is None:
        tolerance_ns = math.inf if period is None else period / 2
    else:
        tolerance_ns = stamp_tolerance_s * 1e9
    warnings: list[str] = []
    estimated = stamp_offset_s is None
    if not estimated:
        offset_ns = stamp_offset_s * 1e9
    elif period is None or not left_ns or not right_ns:
        offset_ns = 0.0
    else:
        est = estimate_stamp_offset(
            left_ns, right_ns, period_ns=period, tolerance_ns=None if stamp_tolerance_s is None else tolerance_ns
        )
        if est.offset_ns is None:
            raise InputError(
                f"{where}: cannot pair the left and right images by header stamp: {est.ambiguous}; "
                f"pass the known offset with --stamp-offset SECONDS (right stamp minus left stamp; "
                f"stamp_offset_s=...), widen or narrow --stamp-tolerance, or re-record with synchronised "
                f"camera stamps"
            )
        offset_ns = est.offset_ns
        if abs(offset_ns) > REPORT_FRACTION * period:
            warnings.append(
                f"{where}: right stamps {'trail' if offset_ns > 0 else 'lead'} the left ones by "
                f"{abs(offset_ns) / 1e6:.1f} ms ({abs(offset_ns) / period:.2f} frame periods, estimated); "
                f"frames were paired on offset-corrected stamps (pass --stamp-offset to set it)"
            )
    corrected = (np.asarray(right_ns, dtype=np.int64) - round(offset_ns)).tolist()
    pairing = pair_by_stamp(left_ns, corrected, tolerance_ns)
    if not pairing.pairs:
        raise InputError(
            f"{where}: no left frame has a right frame within {tolerance_ns / 1e9:.6f} s after correcting "
            f"the stamps by {offset_ns / 1e6:.1f} ms; pass stamp_tolerance_s=... (--stamp-tolerance), "
            f"stamp_offset_s=... (--stamp-offset) or other topics"
        )
    un_l, un_r = len(pairing.unpaired_left), len(pairing.unpaired_right)
    if un_l or un_r:
        warnings.append(
            f"{path}: {un_l} left frames ({left_topic}) and {un_r} right frames ({right_topic}) have no "
            f"partner within {tolerance_ns / 1e6:.3f} ms and were dropped; {len(pairing.pairs)} stereo "
            f"frames remain"
        )
    return StereoStampPairing(
        pairs=pairing.pairs,
        unpaired_left=un_l,
        unpaired_right=un_r,
        offset_s=offset_ns / 1e9,
        offset_estimated=estimated,
        tolerance_s=tolerance_ns / 1e9,
        warnings=tuple(warnings),
    )


# ---------------------------------------------------------------------------------------------------------
# The shared source: two stamped image topics of one recording file


class ImageReader(ABC):
    """Random access to the decoded images of one topic by message ordinal (cheapest in order)."""

    @abstractmethod
    def image(self, ordinal: int) -> np.ndarray:
        """Message ``ordinal`` of the topic as (H, W, 3) uint8 RGB; InputError naming the file when not."""

    @abstractmethod
    def close(self) -> None:
        """Release the file handles."""


class StampedStereoSource(StereoSource):
    """Base of the sources whose frames are two image topics paired by header stamp (MCAP, ROS bags).

    A subclass reads the topics' stamps in its ``__init__``, then calls :meth:`_pair_and_check`; it
    implements :meth:`_image_readers` and :meth:`read_camera_infos`. Attributes: ``left_topic``,
    ``right_topic``, ``stamp_tolerance_s`` (the tolerance used), ``stamp_offset_s`` (right stamp - left
    stamp, seconds, estimated unless given), ``unpaired_left``/``unpaired_right`` (frames without a
    partner).
    """

    left_topic: str
    right_topic: str
    stamp_tolerance_s: float
    stamp_offset_s: float
    unpaired_left: int
    unpaired_right: int

    def _pair_and_check(
        self,
        path: Path,
        stamps: dict[str, list[int]],
        log_times: dict[str, list[int]],
        *,
        stamp_tolerance_s: float | None,
        stamp_offset_s: float | None,
    ) -> None:
        """Check the topics' stamps (:func:`check_stamps`), pair the eyes (:func:`pair_stereo_stamps`), derive
        ``fps`` and stamps, decode the first pair. ``stamps`` / ``log_times``: per topic, ns by message ordinal."""
        check_stamps(path, stamps, log_times, self.warnings)
        self._log_times = log_times
        left_ns, right_ns = stamps[self.left_topic], stamps[self.right_topic]
        self._path = path
        pairing = pair_stereo_stamps(
            left_ns,
            right_ns,
            path=path,
            left_topic=self.left_topic,
            right_topic=self.right_topic,
            stamp_tolerance_s=stamp_tolerance_s,
            stamp_offset_s=stamp_offset_s,
        )
        self._pairs = pairing.pairs
        self.stamp_tolerance_s = pairing.tolerance_s
        self.stamp_offset_s = pairing.offset_s
        self.unpaired_left, self.unpaired_right = pairing.unpaired_left, pairing.unpaired_right
        self.warnings.extend(pairing.warnings)
        paired_left_ns = [left_ns[i] for i, _ in self._pairs]
        t0 = paired_left_ns[0]
        self._stamps_s = [(t - t0) / 1e9 for t in paired_left_ns]
        period = median_period_ns(paired_left_ns)
        if period is None:
            self.fps = 30.0
            self.warnings.append(f"{path}: only one stereo frame; assuming 30 fps")
        else:
            self.fps = 1e9 / period
        # Decode the first pair now: catches unsupported encodings and size mismatches at open time.
        first = next(self._iter_frames(0, 1))
        self.image_size = (int(first.left.shape[1]), int(first.left.shape[0]))

    def __len__(self) -> int:
        return len(self._pairs)

    def _fingerprint_extra(self) -> str:
        extra = f"|{self.left_topic}|{self.right_topic}|{self.stamp_tolerance_s!r}"
        # Appended only when non-zero, so recordings paired as before keep their cache keys.
        return extra + (f"|offset={self.stamp_offset_s!r}" if self.stamp_offset_s else "")

    @abstractmethod
    def _image_readers(self) -> tuple[ImageReader, ImageReader]:
        """Fresh (left, right) readers with their own file handles."""

    @abstractmethod
    def read_camera_infos(self) -> tuple[CameraInfoFields, CameraInfoFields]:
        """The left and right ``CameraInfo`` recorded next to the image topics (InputError when none)."""

    def embedded_calibration(self) -> StereoCalibration:
        """The stereo calibration from the recording's ``CameraInfo`` topics (InputError when none)."""
        from flowkit.calib.loaders import from_camera_info

        return from_camera_info(*self.read_camera_infos())

    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        left, right = self._image_readers()
        size = getattr(self, "image_size", None)  # unset while _pair_and_check decodes the first pair
        try:
            for index in range(start, stop):
                li, ri = self._pairs[index]
                lrgb, rrgb = left.image(li), right.image(ri)
                if lrgb.shape != rrgb.shape:
                    raise InputError(
                        f"{self._path}: frame size mismatch at frame {index}: {self.left_topic} is "
                        f"{lrgb.shape[1]}x{lrgb.shape[0]}, {self.right_topic} is {rrgb.shape[1]}x{rrgb.shape[0]}; "
                        f"both eyes must have the same resolution"
                    )
                if size is not None and (lrgb.shape[1], lrgb.shape[0]) != size:
                    raise InputError(
                        f"{self._path}: frame {index} is {lrgb.shape[1]}x{lrgb.shape[0]} but the "
                        f"episode started at {size[0]}x{size[1]}; all frames must have the same size"
                    )
                yield StereoFrame(index=index, stamp_s=self._stamps_s[index], left=lrgb, right=rrgb)
        finally:
            left.close()
            right.close()
