"""Stage-wise VQA generation (the paper's Sec. on generating VQA data): describe, synthesise, judge.

- :mod:`~halo_policy.vqa.describe`: stage (i), a :class:`Describer` turns an episode into per-frame,
  per-camera object boxes plus task events (:class:`AnnotationDescriber` reads the simulator's
  privileged annotations);
- :mod:`~halo_policy.vqa.offline` and :mod:`~halo_policy.vqa.families`: stage (ii) without an LLM;
- :mod:`~halo_policy.vqa.judge`: stage (iii) without an LLM, checked against the ground truth;
- :mod:`~halo_policy.vqa.openai_backend`: stages (ii) and (iii) through an OpenAI-compatible server;
- :mod:`~halo_policy.vqa.io`: the question file; :func:`load_vqa` is what training reads.

Importing this package pulls in numpy and h5py only (``openai`` is imported when that backend runs).
"""

from halo_policy.vqa.describe import AnnotationDescriber, Describer, EpisodeDescription, EventMark
from halo_policy.vqa.families import FAMILIES, Question, answer_matches
from halo_policy.vqa.generate import BACKENDS, VQASpec, format_summary, generate_vqa
from halo_policy.vqa.io import VQAData, VQAError, VQARecord, dataset_fingerprint, load_vqa
from halo_policy.vqa.openai_backend import LLMConfig

__all__ = [
    "BACKENDS", "FAMILIES", "AnnotationDescriber", "Describer", "EpisodeDescription", "EventMark", "LLMConfig",
    "Question", "VQAData", "VQAError", "VQARecord", "VQASpec", "answer_matches", "dataset_fingerprint",
    "format_summary", "generate_vqa", "load_vqa",
]
