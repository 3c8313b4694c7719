"""The HALO policy: encoders g_obs and g_act, the memory transformer f, the action head.

Interface (lerobot-like):
- `forward(batch) -> (loss, metrics)`: parallel over whole episodes, for training.
- `reset()` clears the memory (every episode start); `predict_action_chunk(obs) -> (B, H, A)` runs
  one query in closed loop, writing the previous step's observation and the actions executed since
  into the memory first. Streaming equals the parallel pass (tests/test_policy.py).

Observations arrive as frozen-backbone features (B, C, n_tokens, feature_dim), from the feature
cache in training and from the live backbone in closed loop; the learned pooling is trained.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from halo_policy.models import batch_keys as K
from halo_policy.models import recurrent  # noqa: F401  (registers the lstm, mamba and merged memories)
from halo_policy.models.config import PROPRIO_VELOCITY, PolicyConfig
from halo_policy.models.encoders import AttentionPool, SpatialKeypoints, TextEncoder, time_embedding
from halo_policy.models.text_head import AnswerVocabulary, TextHead
from halo_policy.models.transformer import MemoryTransformer


class HaloPolicy(nn.Module):
    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = c = config
        d, C = c.d_model, c.num_cameras
        self.pool = AttentionPool(c.feature_dim, d, c.n_heads, num_queries=C,
                                  n_tokens=c.n_tokens if c.token_positions else 0)
        self.keypoints = (SpatialKeypoints(c.feature_dim, d, c.n_tokens, C, c.keypoints) if c.keypoints else None)
        self.proprio_mlp = nn.Sequential(nn.Linear(c.proprio_dim, d), nn.GELU(), nn.Linear(d, d))
        self.action_mlp = nn.Sequential(nn.Linear(c.stride * c.action_dim, d), nn.GELU(), nn.Linear(d, d))
        self.text = TextEncoder(c.text_buckets, c.max_text_tokens, d, c.n_heads)
        self.time_proj = nn.Linear(d, d)
        self.entry_type = nn.Parameter(torch.randn(C + 1, d) * 0.02)  # each camera, the actions
        self.step_role = nn.Parameter(torch.randn(c.tokens_per_step, d) * 0.02)  # instr, cameras, readout
        self.readout = nn.Parameter(torch.randn(d) * 0.02)
        self.oracle_proj = nn.Linear(c.oracle_dim, d) if c.oracle_dim else None
        self.entry_mlp = None
        if c.memory_input != "images":
            if c.memory_input_dim < 1:
                raise ValueError(f"PolicyConfig.memory_input={c.memory_input!r} needs memory_input_dim >= 1 "
                                 "(training sets it from the data)")
            self.entry_mlp = nn.Sequential(nn.Linear(c.memory_input_dim, d), nn.GELU(), nn.Linear(d, d))
        attention = c.attention if c.use_memory else "none"
        self.backbone = MemoryTransformer(d, c.n_heads, c.n_local_layers, c.n_retrieval_layers, c.window,
                                          attention, c.k, c.dropout)
        self.action_head = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, c.horizon * c.action_dim))
        # normalisation statistics, fitted on the training data (`set_normalization`), saved with the weights
        for name, dim in (("action", c.action_dim), ("proprio", c.proprio_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.text_head = None
        if c.answer_vocab:
            self.text_head = TextHead(d, c.n_heads, c.answer_vocab, c.max_answer_tokens, c.dropout)
            self.register_buffer("answer_ids", torch.full((c.answer_vocab,), -1, dtype=torch.long))
        self.frame_ref_proj = (nn.ModuleList(nn.Linear(d, d) for _ in range(K.FRAME_REFERENCE_SLOTS))
                               if c.answer_vocab and c.frame_refs else None)
        keep = torch.ones(c.proprio_dim)
        keep[[i for i in PROPRIO_VELOCITY if i < c.proprio_dim]] = 0.0
        self.register_buffer("proprio_keep", keep, persistent=False)
        self.reset()

    # --- normalisation ---------------------------------------------------------------------------
    def set_normalization(self, action_mean, action_std, proprio_mean, proprio_std) -> None:
        for name, value in (("action_mean", action_mean), ("action_std", action_std),
                            ("proprio_mean", proprio_mean), ("proprio_std", proprio_std)):
            value = torch.as_tensor(value, dtype=torch.float32)
            if name.endswith("std"):
                value = value.clamp_min(1e-3)  # a constant dimension must not blow up
            getattr(self, name).copy_(value)

    def _norm(self, x, kind):
        return (x - getattr(self, f"{kind}_mean")) / getattr(self, f"{kind}_std")

    def _proprio_in(self, proprio):
        x = self._norm(proprio, "proprio")
        if not self.config.use_velocity:
            x = x * self.proprio_keep
        return x

    # --- embeddings ------------------------------------------------------------------------------
    def _time(self, steps):
        emb = self.time_proj(time_embedding(steps, self.config.d_model))
        return emb if self.config.use_time and not self.config.rotary_time else torch.zeros_like(emb)

    def _steps(self, steps):
        """`steps` for the backbone's rotary time codes, or None without them."""
        return steps if self.config.rotary_time else None

    def _camera(self, tokens, which):
        """One camera's tokens (..., n, f) -> its embedding (..., d): pooled content plus keypoints."""
        emb = self.pool(tokens, which)
        if self.keypoints is not None:
            emb = emb + self.keypoints(tokens, which)
        return emb

    def embed_observations(self, features, proprio, steps, with_proprio: bool = True):
        """features (..., C, n, f), proprio (..., P), steps (...) -> per-camera embeddings (..., C, d);
        `with_proprio` False leaves the proprioception out (memory entries with memory_proprio=False)."""
        return self._cameras(features) + self._extra(proprio, steps, with_proprio)[..., None, :]

    def _cameras(self, features):
        """Each camera's image embedding and entry type (..., C, d), without time or proprioception."""
        C = self.config.num_cameras
        cams = torch.stack([self._camera(features[..., i, :, :], i) for i in range(C)], dim=-2)
        return cams + self.entry_type[:C]

    def _extra(self, proprio, steps, with_proprio: bool = True):
        """What every camera entry carries besides its image: the time and (optionally) the proprioception."""
        t = self._time(steps)
        return t + self.proprio_mlp(self._proprio_in(proprio)) if with_proprio else t

    def embed_memory_inputs(self, vectors, proprio, steps):
        """vectors (..., C, M) (baselines/memory_inputs.py), proprio (..., P), steps (...) -> (..., C, d)."""
        extra = self._extra(proprio, steps, self.config.memory_proprio)
        return self.entry_mlp(vectors) + extra[..., None, :] + self.entry_type[:self.config.num_cameras]

    def embed_actions(self, actions, steps):
        """actions (..., stride, A) executed after an observation, steps (...) -> (..., d)."""
        flat = self._norm(actions, "action").flatten(-2)
        return self.action_mlp(flat) + self._time(steps) + self.entry_type[-1]

    def step_tokens(self, obs_emb, text_emb, steps, oracle=None):
        """The query step's tokens: instruction (text_emb (..., 1, d)), one per camera,
        readout -> (..., T, d); the oracle policy's privileged features (..., O) are added to the readout."""
        t = self._time(steps)
        readout = self.readout + t
        if self.oracle_proj is not None:
            if oracle is None:
                raise ValueError(f"policy {self.config.policy!r} needs the privileged features "
                                 f"({K.QUERY_ORACLE!r} in training, {K.ORACLE!r} in closed loop)")
            readout = readout + self.oracle_proj(oracle)
        tokens = torch.cat([text_emb + t[..., None, :], obs_emb, readout[..., None, :]], dim=-2)
        return tokens + self.step_role

    def actions_from(self, readout):
        c = self.config
        return self.action_head(readout).unflatten(-1, (c.horizon, c.action_dim))

    # --- training ----------------------------------------------------------------------------------
    def _memory(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The episodes' memory entries (B, N, d), their validity (B, N) and control steps (B, N), in
        time order."""
        c = self.config
        feats, proprio = batch[K.FEATURES], batch[K.PROPRIO]  # (B, F, C, n, f), (B, F, P)
        B, Fr = proprio.shape[:2]
        frame_steps = (torch.arange(Fr, device=proprio.device) * c.stride).expand(B, Fr)
        if self.entry_mlp is not None:
            if K.MEMORY_INPUT not in batch:
                raise ValueError(f"policy {c.policy!r} needs its memory input ({K.MEMORY_INPUT!r} in the batch)")
            emb = self.embed_memory_inputs(batch[K.MEMORY_INPUT], proprio, frame_steps)  # (B, F, C, d)
        else:
            cams = self._cameras(feats)  # (B, F, C, d)
            emb = cams + self._extra(proprio, frame_steps, c.memory_proprio)[..., None, :]
        if c.action_entries:
            act_emb = self.embed_actions(batch[K.STRIDE_ACTIONS], frame_steps)  # (B, F, d)
            emb = torch.cat([emb, act_emb[:, :, None]], dim=2)
        valid = batch[K.FRAME_VALID] if c.use_memory else torch.zeros_like(batch[K.FRAME_VALID])
        entry_valid = valid[:, :, None].expand(B, Fr, c.entries_per_stride).flatten(1)
        entry_steps = frame_steps[:, :, None].expand(B, Fr, c.entries_per_stride).flatten(1)
        return emb.flatten(1, 2), entry_valid, entry_steps

    def _retrieval_valid(self, batch: dict) -> torch.Tensor | None:
        """(B, N) the entries the retrieval layers may see: keyframes only for the hand_designed memory."""
        if not self.config.keyframes_only:
            return None
        if K.FRAME_KEY not in batch:
            raise ValueError(f"policy {self.config.policy!r} needs keyframe flags ({K.FRAME_KEY!r} in the batch)")
        keys = batch[K.FRAME_KEY]
        return keys[:, :, None].expand(*keys.shape, self.config.entries_per_stride).flatten(1)

    def _question_steps(self, batch: dict) -> torch.Tensor:
        """Step tokens (B, V, T, d) of the questions: their frame's observation, the question in place
        of the instruction."""
        B, V = batch[K.VQA_STEPS].shape
        question = self.text(batch[K.VQA_QUESTION].flatten(0, 1), batch[K.VQA_QUESTION_MASK].flatten(0, 1))
        obs = self.embed_observations(batch[K.VQA_FEATURES], batch[K.VQA_PROPRIO], batch[K.VQA_STEPS])
        blank = None if self.oracle_proj is None else obs.new_zeros(B, V, self.config.oracle_dim)  # no oracle for questions
        question = question.view(B, V, *question.shape[1:])
        if self.frame_ref_proj is not None and K.VQA_FRAME_REFS in batch:
            refs = batch[K.VQA_FRAME_REFS]
            if self.config.rotary_time:  # how far back the named frames lie, the only time rotary codes know
                refs = torch.where(refs >= 0, (batch[K.VQA_STEPS][..., None] - refs).clamp_min(0), refs)
            question = question + self._frame_refs(refs)[:, :, None]
        return self.step_tokens(obs, question, batch[K.VQA_STEPS], blank)

    def _frame_refs(self, refs: torch.Tensor) -> torch.Tensor:
        """refs (..., R) control steps of the frames a question names, -1 for none -> (..., d): each
        named frame's time code projected by its slot's layer, summed."""
        d = self.config.d_model
        codes = time_embedding(refs.clamp_min(0), d) * (refs >= 0)[..., None]  # (..., R, d)
        return sum(proj(codes[..., r, :]) for r, proj in enumerate(self.frame_ref_proj))

    def forward(self, batch: dict, vqa_weight: float = 1.0, il_weight: float = 1.0) -> tuple[torch.Tensor, dict]:
        """Loss il_weight * L_IL + vqa_weight * L_VQA (the VQA term when the batch has questions).
        Action queries and questions share one pass over the memory."""
        c = self.config
        entries, entry_valid, entry_steps = self._memory(batch)
        text_emb = self.text(batch[K.TEXT], batch[K.TEXT_MASK])  # (B, 1, d)
        q_steps = batch[K.QUERY_STEPS]
        q_obs = self.embed_observations(batch[K.QUERY_FEATURES], batch[K.QUERY_PROPRIO], q_steps)  # (B, Q, C, d)
        steps = self.step_tokens(q_obs, text_emb[:, None], q_steps, batch.get(K.QUERY_ORACLE))  # (B, Q, T, d)
        strides = batch[K.QUERY_STRIDES]
        Q = steps.shape[1]
        has_vqa = K.VQA_ANSWER in batch and self.text_head is not None
        if has_vqa:  # questions ride along as extra queries
            steps = torch.cat([steps, self._question_steps(batch)], dim=1)
            strides = torch.cat([strides, batch[K.VQA_STRIDES]], dim=1)
            q_steps = torch.cat([q_steps, batch[K.VQA_STEPS]], dim=1)
        out = self.backbone(entries, steps, c.entries_per_stride, strides, entry_valid, self._retrieval_valid(batch),
                            self._steps(entry_steps), self._steps(q_steps))
        pred = self.actions_from(out[:, :Q, -1])  # (B, Q, H, A), normalised
        target = self._norm(batch[K.TARGET_ACTIONS], "action")
        mask = batch[K.TARGET_MASK][..., None].float()
        l1 = (F.l1_loss(pred, target, reduction="none") * mask).sum() / (mask.sum() * c.action_dim).clamp_min(1)
        loss = il_weight * l1
        metrics = {"l1": float(l1.detach())}
        if has_vqa:
            answers, amask = batch[K.VQA_ANSWER].flatten(0, 1), batch[K.VQA_ANSWER_MASK].flatten(0, 1)
            ce, acc = self.text_head.loss(out[:, Q:].flatten(0, 1), answers, amask)
            metrics |= {"vqa_ce": float(ce.detach()), "vqa_token_acc": float(acc)}
            loss = loss + vqa_weight * ce
        return loss, metrics

    @torch.no_grad()
    def answer(self, batch: dict) -> list[list[str]]:
        """Greedy answers to the batch's questions, as text: (B, V) strings."""
        if self.text_head is None:
            raise ValueError(f"policy {self.config.policy!r} was built without a text head (answer_vocab=0)")
        entries, entry_valid, entry_steps = self._memory(batch)
        out = self.backbone(entries, self._question_steps(batch), self.config.entries_per_stride,
                            batch[K.VQA_STRIDES], entry_valid, self._retrieval_valid(batch),
                            self._steps(entry_steps), self._steps(batch[K.VQA_STEPS]))
        B, V = batch[K.VQA_STEPS].shape
        tokens = self.text_head.greedy(out.flatten(0, 1)).view(B, V, -1)
        vocab = AnswerVocabulary.from_ids(self.answer_ids.tolist())
        return [[vocab.decode(tokens[b, v].tolist()) for v in range(V)] for b in range(B)]

    # --- closed loop -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the memory: call at every episode start."""
        self.state = None
        self._pending_obs = None  # the last query's observation embeddings, written at the next query
        self._pending_key = None  # and whether it was a keyframe (hand_designed)
        self._step = 0

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict, offset: int = 0) -> torch.Tensor:
        """One query. obs: features (B, C, n, f), proprio (B, P), text/text_mask (B, L), and
        actions_since (B, stride, A), the actions executed since the previous query (ignored at the
        first). Returns (B, horizon, A) actions in the env's units.

        `offset` in 1..stride-1 replans between memory strides: a query `offset` steps after the
        last stride query that reads the memory as that query left it and writes nothing (training
        on every-step frames, `halo collect --frame-every 1`, asks exactly such queries)."""
        c = self.config
        if offset:
            if not 0 < offset < c.stride:
                raise ValueError(f"offset must be in 0..{c.stride - 1} (steps since the last stride query), got {offset}")
            if self.state is None:
                raise ValueError("an offset query needs a stride query first (offset 0 at the episode start)")
            steps = torch.full((obs[K.PROPRIO].shape[0],), self._step - c.stride + offset, device=obs[K.PROPRIO].device)
            return self._query_chunk(obs, steps)[0]
        if self.state is None:
            self.state = self.backbone.new_state()
        B = obs[K.PROPRIO].shape[0]
        if c.keyframes_only and K.KEYFRAME not in obs:
            raise ValueError(f"policy {c.policy!r} needs obs[{K.KEYFRAME!r}]: whether this observation is a keyframe")
        keep = None
        if self._pending_key is not None:
            keep = self._pending_key[:, None].expand(B, c.entries_per_stride)
        prev = torch.full((B, c.entries_per_stride), self._step - c.stride, device=obs[K.PROPRIO].device)
        if self._pending_obs is not None and c.use_memory and not c.action_entries:
            self.state = self.backbone.append_entries(self.state, self._pending_obs, keep, self._steps(prev))
        elif self._pending_obs is not None and c.use_memory:
            since = obs.get(K.ACTIONS_SINCE)
            if since is None or tuple(since.shape) != (B, c.stride, c.action_dim):
                raise ValueError(f"obs[{K.ACTIONS_SINCE!r}] must hold the {c.stride} actions executed since the "
                                 f"last query, shape {(B, c.stride, c.action_dim)}; got "
                                 f"{None if since is None else tuple(since.shape)}")
            act = self.embed_actions(obs[K.ACTIONS_SINCE], prev[:, 0])
            entries = torch.cat([self._pending_obs, act[:, None]], dim=1)  # (B, C+1, d)
            self.state = self.backbone.append_entries(self.state, entries, keep, self._steps(prev))
        steps = torch.full((B,), self._step, device=obs[K.PROPRIO].device)
        pred, obs_emb = self._query_chunk(obs, steps)  # obs_emb: this frame's memory entries
        if self.entry_mlp is not None:  # what enters the memory at the next query: this frame's vectors
            if K.MEMORY_INPUT_NOW not in obs:
                raise ValueError(f"policy {c.policy!r} needs obs[{K.MEMORY_INPUT_NOW!r}]: its memory input now")
            self._pending_obs = self.embed_memory_inputs(obs[K.MEMORY_INPUT_NOW], obs[K.PROPRIO], steps)
        else:
            self._pending_obs = obs_emb
        self._pending_key = torch.as_tensor(obs[K.KEYFRAME], dtype=torch.bool).reshape(B) if c.keyframes_only else None
        self._step += c.stride
        return pred

    def _query_chunk(self, obs: dict, steps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the action chunk (B, horizon, A) in env units, the frame's memory entries (B, C, d)) of a
        query at `steps` on the memory as it stands."""
        c = self.config
        cams = self._cameras(obs[K.FEATURES])  # (B, C, d)
        obs_emb = cams + self._extra(obs[K.PROPRIO], steps)[:, None]
        text_emb = self.text(obs[K.TEXT], obs[K.TEXT_MASK])
        out = self.backbone.query(self.state, self.step_tokens(obs_emb, text_emb, steps, obs.get(K.ORACLE)),
                                  self._steps(steps))
        pred = self.actions_from(out[:, -1]) * self.action_std + self.action_mean
        if c.binary_actions:
            dims = list(c.binary_actions)
            pred[..., dims] = torch.where(pred[..., dims] >= 0, 1.0, -1.0)
        entries = obs_emb if c.memory_proprio else cams + self._extra(obs[K.PROPRIO], steps, False)[:, None]
        return pred, entries
