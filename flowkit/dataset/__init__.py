"""flowkit.dataset: SurgFlow contact-flow episodes as LeRobot v3.0 datasets.

- :mod:`~flowkit.dataset.keys`: the feature keys (the one place they are spelled);
- :mod:`~flowkit.dataset.episode`: :class:`EpisodeArrays`, what the writer receives per recording;
- :mod:`~flowkit.dataset.targets`: pure-numpy contact-flow targets (Eqs. 1-2) and quality figures;
- :mod:`~flowkit.dataset.writer`: :func:`write_dataset` (resumable, stage-and-swap crash safety);
- :mod:`~flowkit.dataset.summary`, :mod:`~flowkit.dataset.validate`: :func:`summarize`, :func:`validate`;
- :mod:`~flowkit.dataset.merge`: :func:`merge_datasets` (per-task datasets into one multi-task dataset).

See docs/dataset.md and schemas/dataset.schema.json.
"""

from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import EpisodeArrays, EpisodeSource, LazyEpisode, load_gt_actions
from flowkit.dataset.features import DatasetLayout, build_features
from flowkit.dataset.merge import MergeConfig, MergedInput, MergeResult, merge_datasets
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.dataset.summary import EpisodeSummary, Summary, render_summary, summarize
from flowkit.dataset.targets import EpisodeTargets, contact_flow_targets, episode_quality, episode_targets
from flowkit.dataset.validate import Issue, ValidationReport, validate
from flowkit.dataset.writer import WriteResult, recover, write_dataset, written_sources

__all__ = [
    "DatasetLayout",
    "DatasetWriterConfig",
    "EpisodeArrays",
    "EpisodeSource",
    "EpisodeSummary",
    "EpisodeTargets",
    "Issue",
    "LazyEpisode",
    "MergeConfig",
    "MergeResult",
    "MergedInput",
    "Summary",
    "ValidationReport",
    "WriteResult",
    "build_features",
    "contact_flow_targets",
    "episode_arrays",
    "episode_quality",
    "episode_targets",
    "load_dataset",
    "load_gt_actions",
    "merge_datasets",
    "recover",
    "render_summary",
    "summarize",
    "validate",
    "write_dataset",
    "written_sources",
]
