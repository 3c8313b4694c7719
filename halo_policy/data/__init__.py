"""Episode data: the in-memory :class:`Episode`, its HDF5 store, summaries and preview videos.

Importing this package pulls in numpy and h5py only (imageio is imported when a video is written).
"""

from halo_policy.data.episode import Episode
from halo_policy.data.store import (
    FORMAT_VERSION,
    DatasetError,
    DatasetStore,
    EpisodeReader,
    open_episode,
    read_episode,
    write_episode,
)
from halo_policy.data.summary import (
    Problem,
    dataset_summary,
    format_problems,
    format_summary,
    validate_dataset,
)
from halo_policy.data.video import write_episode_video

__all__ = [
    "FORMAT_VERSION",
    "DatasetError",
    "DatasetStore",
    "Episode",
    "EpisodeReader",
    "Problem",
    "dataset_summary",
    "format_problems",
    "format_summary",
    "open_episode",
    "read_episode",
    "validate_dataset",
    "write_episode",
    "write_episode_video",
]
