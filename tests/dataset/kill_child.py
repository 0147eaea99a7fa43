"""Child process of the kill test: writes rec_0..rec_2; with --hang-after-frames it stalls inside
rec_1's frame stream (after touching --marker) so the parent can SIGKILL it mid-episode."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import LazyEpisode
from flowkit.dataset.writer import write_dataset
from tests.dataset.synthetic import make_episode, stereo_frames

NAMES = ("rec_0", "rec_1", "rec_2")


def hanging_frames(seed: int, after: int, marker: Path):
    for t, pair in enumerate(stereo_frames(8, seed)):
        if t == after:
            marker.write_text("mid-episode\n")
            time.sleep(120)  # killed here
        yield pair


def episodes(hang_after: int | None, marker: Path | None):
    for seed, name in enumerate(NAMES):
        if hang_after is not None and name == "rec_1":

            def load(seed=seed, name=name):
                from dataclasses import replace

                return replace(make_episode(name, seed=seed), frames=hanging_frames(seed, hang_after, marker))

            yield LazyEpisode(name, load)
        else:
            yield LazyEpisode(name, lambda seed=seed, name=name: make_episode(name, seed=seed))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("root", type=Path)
    parser.add_argument("--hang-after-frames", type=int, default=None)
    parser.add_argument("--marker", type=Path, default=None)
    args = parser.parse_args()
    write_dataset(
        args.root,
        "flowkit/test",
        episodes(args.hang_after_frames, args.marker),
        DatasetWriterConfig(parallel_encoding=False),
    )


if __name__ == "__main__":
    main()
