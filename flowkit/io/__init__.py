"""flowkit.io: reading stereo recordings (video pair, side-by-side video, frame folders, MCAP, ROS bags).

``discover_episodes(path)`` finds episodes, ``open_source(spec)`` opens one as a lazily streamed
:class:`StereoSource` of raw RGB :class:`StereoFrame` pairs. See ``docs/inputs.md`` for accepted forms.
"""

from flowkit.io.discover import ACCEPTED_FORMS, SkippedEpisode, discover_episodes, open_source, scan_episodes
from flowkit.io.source import EPISODE_KINDS, EpisodeSpec, StereoFrame, StereoSource

__all__ = [
    "ACCEPTED_FORMS",
    "EPISODE_KINDS",
    "EpisodeSpec",
    "SkippedEpisode",
    "StereoFrame",
    "StereoSource",
    "discover_episodes",
    "open_source",
    "scan_episodes",
]
