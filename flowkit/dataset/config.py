"""Configuration of the contact-flow dataset writer."""

from __future__ import annotations

from dataclasses import dataclass

from flowkit.errors import ConfigError

# Codecs LeRobot 0.4.4 can encode in software (hardware encoders are accepted too, see LeRobot's
# VALID_VIDEO_CODECS). Default chosen by benchmarks/bench_dataset.py, see docs/dataset.md.
SOFTWARE_VCODECS: tuple[str, ...] = ("h264", "libsvtav1", "hevc")
DEFAULT_VCODEC = "h264"


@dataclass(frozen=True, kw_only=True)
class DatasetWriterConfig:
    """How :func:`flowkit.dataset.writer.write_dataset` writes a LeRobot v3.0 contact-flow dataset."""

    vcodec: str = DEFAULT_VCODEC
    """Video codec of both stereo streams, passed to LeRobot (``h264``, ``libsvtav1``, ``hevc``, or a
    hardware encoder such as ``h264_nvenc``). ``h264`` encodes 1.2-1.6x faster than LeRobot's default
    ``libsvtav1`` on CPU at 640x480 and gives smaller files at LeRobot's crf 30
    (benchmarks/bench_dataset.py, docs/dataset.md)."""

    include_actions: bool | None = None
    """Write LeRobot's conventional ``observation.state``/``action`` features from the recording's
    kinematics (a simulator recording's ``gt/``): per arm the end-effector position (m, object frame),
    orientation as a quaternion (qx, qy, qz, qw) and jaw angle (rad); ``action`` is the next frame's
    state (docs/dataset.md). None (default): on when the episode has kinematics
    (``EpisodeArrays.ee_pose_world``), and, when adding to an existing dataset, only if that dataset
    has them; True: required (an episode without kinematics is refused); False: never. Stock LeRobot
    policies (``lerobot-train --policy.type=act``) need them; the SurgFlow path never reads them."""

    commit_every: int = 1
    """Episodes written per stage-and-swap commit. 1: a crash loses at most the episode being written;
    larger values make fewer, bigger parquet/mp4 files but lose up to this many episodes on a crash."""

    commit_interval_s: float | None = None
    """Also commit after the episode during which this many seconds have passed since the commit began
    (None: only ``commit_every`` counts). Each commit reopens the dataset through LeRobot, which costs
    more as the dataset grows, so ``flowkit extract`` commits by time (pipelines/default.yaml): a crash
    then loses at most this long of writing, and the stage cache keeps everything needed to redo it."""

    streaming_encoding: bool = True
    """Encode video while frames arrive instead of writing a PNG per frame first (LeRobot
    ``streaming_encoding``): about 5x the write throughput at 640x480 (docs/dataset.md). False uses
    LeRobot's PNG-then-encode path."""

    parallel_encoding: bool = True
    """Encode the two stereo streams in two processes (LeRobot ``save_episode(parallel_encoding=)``)."""

    encoder_threads: int | None = None
    """Threads per video encoder; None lets the codec choose."""

    video_backend: str | None = None
    """Decoder used when reopening the dataset: ``pyav``, ``torchcodec`` or None (probe torchcodec once,
    fall back to pyav)."""

    robot_type: str | None = None
    """LeRobot ``robot_type`` in meta/info.json. None (default): the first episode's
    ``EpisodeArrays.robot_type`` (the recording's ``meta.json`` ``robot``, e.g. ``dvrk``), itself None
    when the recording does not name its robot."""

    def __post_init__(self) -> None:
        if not isinstance(self.vcodec, str) or not self.vcodec:
            raise ConfigError(
                f"DatasetWriterConfig.vcodec must name a codec, e.g. 'h264', got {self.vcodec!r}"
            )
        if not isinstance(self.commit_every, int) or self.commit_every < 1:
            raise ConfigError(
                f"DatasetWriterConfig.commit_every must be an integer >= 1, got {self.commit_every!r}"
            )
        if self.commit_interval_s is not None and not self.commit_interval_s > 0:
            raise ConfigError(
                f"DatasetWriterConfig.commit_interval_s must be > 0 seconds or None, got {self.commit_interval_s!r}"
            )
        if self.include_actions not in (None, True, False):
            raise ConfigError(
                f"DatasetWriterConfig.include_actions must be true, false or null (on when the recording has "
                f"kinematics), got {self.include_actions!r}"
            )
        if self.robot_type is not None and (not isinstance(self.robot_type, str) or not self.robot_type):
            raise ConfigError(
                f"DatasetWriterConfig.robot_type must be a robot name such as 'dvrk' or None, got {self.robot_type!r}"
            )
        if self.encoder_threads is not None and self.encoder_threads < 1:
            raise ConfigError(
                f"DatasetWriterConfig.encoder_threads must be None or >= 1, got {self.encoder_threads!r}"
            )
        if self.video_backend not in (None, "pyav", "torchcodec", "video_reader"):
            raise ConfigError(
                f"DatasetWriterConfig.video_backend must be 'pyav', 'torchcodec' or None, got {self.video_backend!r}"
            )
