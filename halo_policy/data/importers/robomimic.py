"""Read a robomimic HDF5 dataset (one file; demonstrations under ``data/demo_N``).

The layout read::

    data                      attrs: env_args (JSON: env_name, env_kwargs.control_freq, ...), total
    data/demo_N               attrs: num_samples; optional language_instruction / lang
      actions                 (T, A) float
      obs/<key>               (T, ...) per observation key, e.g. agentview_image (T, H, W, 3) uint8,
                              robot0_eye_in_hand_image, robot0_eef_pos (T, 3), robot0_eef_quat (T, 4),
                              robot0_gripper_qpos (T, 2)

Defaults: cameras ``agentview <- agentview_image``, ``wrist <- robot0_eye_in_hand_image`` (else every
``*_image``/``*_rgb`` key, named without the suffix), state ``robot0_eef_pos + robot0_eef_quat + robot0_gripper_qpos`` (those
present), action ``actions``, rate ``env_kwargs.control_freq`` (robosuite: 20 Hz) unless ``--fps``.
robomimic has no language: the instruction is ``--instruction``, else a demo's
``language_instruction``/``lang`` attribute, else ``problem_info.language_instruction`` (LIBERO-style
files), else the environment name.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from halo_policy.data.importers.base import (
    DataImportError, ImportSpec, SourceEpisode, check_frames, check_vector, default_camera_map,
)

DEFAULT_CAMERAS = {"agentview": "agentview_image", "wrist": "robot0_eye_in_hand_image"}
DEFAULT_STATE = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
DEFAULT_ACTION = "actions"
DEFAULT_FPS = 20.0  # robosuite's default control frequency
_DEMO = re.compile(r"^demo_(\d+)$")


def _json_attr(attrs, key: str) -> Any:
    raw = attrs.get(key)
    if raw is None:
        return None
    try:
        return json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except json.JSONDecodeError:
        return None


def _str_attr(attrs, key: str) -> str | None:
    raw = attrs.get(key)
    if raw is None:
        return None
    return raw.decode() if isinstance(raw, bytes) else str(raw)


class RobomimicSource:
    format = "robomimic"

    def __init__(self, spec: ImportSpec) -> None:
        self.spec = spec
        self.path = Path(spec.src)
        if not self.path.is_file():
            raise DataImportError(f"{self.path}: no such robomimic HDF5 file")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DataImportError(f"{self.path}: not a readable HDF5 file (truncated or corrupted?): {exc}") from exc
        if not isinstance(self.file.get("data"), h5py.Group):
            raise DataImportError(f"{self.path}: no 'data' group; not a robomimic dataset")
        self.data = self.file["data"]
        self.demos = sorted((k for k in self.data if _DEMO.match(k)), key=lambda k: int(_DEMO.match(k).group(1)))
        if not self.demos:
            raise DataImportError(f"{self.path}: no data/demo_N groups")
        env_args = _json_attr(self.data.attrs, "env_args") or {}
        self.env_name = str(env_args.get("env_name") or "")
        rate = (env_args.get("env_kwargs") or {}).get("control_freq")
        self.fps = float(spec.fps or rate or DEFAULT_FPS)
        problem = _json_attr(self.data.attrs, "problem_info") or {}
        self.file_instruction = problem.get("language_instruction") if isinstance(problem, dict) else None
        first_obs = self.data[self.demos[0]].get("obs")
        obs_keys = list(first_obs) if isinstance(first_obs, h5py.Group) else []
        if spec.cameras:
            self.cameras = dict(spec.cameras)
        elif all(k in obs_keys for k in DEFAULT_CAMERAS.values()):
            self.cameras = dict(DEFAULT_CAMERAS)
        else:
            images = [k for k in obs_keys if k.endswith("_image") or k.endswith("_rgb")]
            self.cameras = default_camera_map(images, f"{self.path}: {self.demos[0]}/obs",
                                              short=lambda k: k.removesuffix("_image").removesuffix("_rgb"))
        self.state_keys = list(spec.state_keys or [k for k in DEFAULT_STATE if k in obs_keys])
        if not self.state_keys:
            raise DataImportError(f"{self.path}: {self.demos[0]}/obs has none of the default state keys "
                                  f"{', '.join(DEFAULT_STATE)}; pass --state-keys (obs keys: {', '.join(obs_keys)})")
        self.action_key = spec.action_key or DEFAULT_ACTION

    def identity(self) -> dict[str, Any]:
        return {"format": self.format, "path": str(self.path.resolve()), "cameras": dict(self.cameras),
                "state_keys": list(self.state_keys), "action_key": self.action_key,
                "instruction": self.spec.instruction}

    def episode_names(self) -> list[str]:
        return list(self.demos)

    def _dataset(self, demo: str, key: str, obs: bool) -> h5py.Dataset:
        name = f"{demo}/obs/{key}" if obs else f"{demo}/{key}"
        ds = self.data.get(name)
        if not isinstance(ds, h5py.Dataset):
            raise DataImportError(f"{self.path}: {demo}: missing key {name!r}")
        return ds

    def preflight(self, names: list[str]) -> None:
        for demo in names:
            where = f"{self.path}: {demo}"
            try:
                actions = self._dataset(demo, self.action_key, obs=False)
                T = actions.shape[0] if actions.ndim else 0
                if actions.ndim != 2 or T < 1:
                    raise DataImportError(f"{where}: key {self.action_key!r} has shape {actions.shape}, "
                                          "expected (T, A)")
                for key in self.state_keys:
                    ds = self._dataset(demo, key, obs=True)
                    if ds.ndim not in (1, 2) or ds.shape[0] != T:
                        raise DataImportError(f"{where}: key obs/{key!r} has shape {ds.shape}, expected ({T}, D)")
                for cam, key in self.cameras.items():
                    ds = self._dataset(demo, key, obs=True)
                    if ds.ndim != 4 or ds.shape[0] != T or ds.shape[-1] != 3:
                        raise DataImportError(f"{where}: key obs/{key!r} (camera {cam}) has shape {ds.shape}, "
                                              f"expected ({T}, H, W, 3)")
            except (OSError, KeyError, ValueError) as exc:
                if isinstance(exc, DataImportError):
                    raise
                raise DataImportError(f"{where}: unreadable (truncated or corrupted file?): {exc}") from exc

    def _read(self, demo: str, key: str, obs: bool) -> np.ndarray:
        ds = self._dataset(demo, key, obs)
        try:
            return ds[()]
        except (OSError, ValueError) as exc:
            raise DataImportError(f"{self.path}: {demo}: cannot read key {ds.name!r} (corrupted or truncated "
                                  f"data): {exc}") from exc

    def load(self, name: str) -> SourceEpisode:
        where = f"{self.path}: {name}"
        actions = check_vector(self._read(name, self.action_key, False), f"{where}, key {self.action_key!r}")
        T = actions.shape[0]
        state = np.concatenate([check_vector(self._read(name, k, True), f"{where}, key obs/{k!r}", T)
                                for k in self.state_keys], axis=1)
        frames = {cam: check_frames(self._read(name, key, True), f"{where}, key obs/{key!r}")
                  for cam, key in self.cameras.items()}
        attrs = self.data[name].attrs
        instruction = (self.spec.instruction or _str_attr(attrs, "language_instruction") or _str_attr(attrs, "lang")
                       or self.file_instruction or self.env_name)
        if not instruction:
            raise DataImportError(f"{where}: no instruction text in the file; pass --instruction TEXT")
        return SourceEpisode(name=name, instruction=str(instruction), frames=frames, state=state, actions=actions,
                             meta={"format": self.format, "demo": name, "env_name": self.env_name,
                                   "keys": {"cameras": dict(self.cameras), "state": list(self.state_keys),
                                            "action": self.action_key}})
