"""The text head: one transformer block that decodes an answer about the history, token by token.

It reads the backbone's output tokens for the query step (which saw the memory, the current
observation and the question in place of the instruction) through cross-attention, and predicts the
answer's Qwen3 tokens autoregressively: teacher forcing in training, greedy decoding at evaluation.

The softmax runs over the Qwen3 ids that occur in the training answers (`AnswerVocabulary`), plus an
end-of-answer id. Answers are short ("2", "left", "[12, 30, 20, 41]", "frames 3-9"), and a full
151,669-way output layer would hold 19 M parameters at d=128 and dominate a CPU training step; the
ids decoded are still Qwen3 ids, so `decode` returns real text.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from halo_policy.models.transformer import MLP

EOS = 0  # index of the end-of-answer token in every AnswerVocabulary
BOS_BUCKET = 0  # input embedding slot of the start token (index 0 is EOS as an output, BOS as an input)


class AnswerVocabulary:
    """Qwen3 ids of the training answers <-> compact output indices (0 is end-of-answer). A box is
    written as ordinary tokens, its digits and brackets."""

    def __init__(self, qwen_ids: Iterable[int]):
        self.ids = [-1] + sorted({int(i) for i in qwen_ids} - {-1})
        self.index = {q: i for i, q in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_ids(cls, ids: Iterable[int]) -> "AnswerVocabulary":
        """The vocabulary a policy saved (its `answer_ids` buffer)."""
        ids = [int(i) for i in ids]
        vocab = cls(ids)
        if vocab.ids != ids:
            raise ValueError(f"answer ids {ids[:8]}... are not a saved answer vocabulary")
        return vocab

    @classmethod
    def from_answers(cls, answers: Iterable[str]) -> "AnswerVocabulary":
        from halo_policy.models.text import encode_text

        return cls(i for a in answers for i in encode_text(a, 10_000))

    def encode(self, answer: str, max_tokens: int) -> np.ndarray:
        """Compact indices of `answer` followed by EOS; ids outside the vocabulary raise KeyError, an
        answer longer than `max_tokens - 1` tokens raises ValueError (never trained cut short)."""
        from halo_policy.models.text import encode_text

        out = [self.index[i] for i in encode_text(answer, 10_000)]
        if len(out) > max_tokens - 1:
            raise ValueError(f"answer {answer!r} has more than {max_tokens - 1} tokens; raise "
                             "PolicyConfig.max_answer_tokens")
        return np.array(out + [EOS], np.int64)

    def decode(self, indices: Iterable[int]) -> str:
        """Text of the compact indices up to the first EOS."""
        from halo_policy.models.text import qwen3_tokenizer

        ids = []
        for i in indices:
            if int(i) == EOS:
                break
            ids.append(self.ids[int(i)])
        return qwen3_tokenizer().decode(ids)


class TextHead(nn.Module):
    """One pre-norm decoder block (causal self-attention, cross-attention, MLP) and an output layer."""

    def __init__(self, d: int, n_heads: int, vocab_size: int, max_tokens: int, dropout: float = 0.0):
        super().__init__()
        self.max_tokens = max_tokens
        self.embed = nn.Embedding(vocab_size, d)  # input: BOS at 0, then the answer's own tokens
        self.pos = nn.Parameter(torch.randn(max_tokens, d) * 0.02)
        self.norm1, self.norm2, self.norm3, self.norm_out = (nn.LayerNorm(d) for _ in range(4))
        self.self_attn = nn.MultiheadAttention(d, n_heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, n_heads, batch_first=True)
        self.mlp = MLP(d, 4 * d, dropout)
        self.out = nn.Linear(d, vocab_size)

    def logits(self, context: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """context (M, T, d) the query step's backbone outputs; inputs (M, L) compact indices starting
        with BOS -> (M, L, vocab) logits of the next token at every position."""
        L = inputs.shape[1]
        x = self.embed(inputs) + self.pos[:L]
        causal = torch.triu(torch.ones(L, L, dtype=torch.bool, device=x.device), 1)
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h, attn_mask=causal, need_weights=False)[0]
        x = x + self.cross_attn(self.norm2(x), context, context, need_weights=False)[0]
        x = x + self.mlp(self.norm3(x))
        return self.out(self.norm_out(x))

    def loss(self, context: torch.Tensor, answers: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Teacher-forced cross-entropy. answers (M, L) compact indices ending in EOS, mask (M, L).
        Returns (mean loss over answer tokens, token accuracy)."""
        inputs = torch.cat([torch.full_like(answers[:, :1], BOS_BUCKET), answers[:, :-1]], dim=1)
        logits = self.logits(context, inputs)
        m = mask.float()
        ce = F.cross_entropy(logits.flatten(0, 1), answers.flatten(), reduction="none").view_as(m)
        loss = (ce * m).sum() / m.sum().clamp_min(1)
        acc = ((logits.argmax(-1) == answers).float() * m).sum() / m.sum().clamp_min(1)
        return loss, acc

    @torch.no_grad()
    def greedy(self, context: torch.Tensor) -> torch.Tensor:
        """Greedy decoding -> (M, max_tokens) compact indices; everything after the first EOS is EOS."""
        M = context.shape[0]
        seq = torch.full((M, 1), BOS_BUCKET, dtype=torch.long, device=context.device)
        done = torch.zeros(M, dtype=torch.bool, device=context.device)
        out = []
        for _ in range(self.max_tokens):
            nxt = self.logits(context, seq)[:, -1].argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, EOS), nxt)
            out.append(nxt)
            done |= nxt == EOS
            if bool(done.all()):
                break
            seq = torch.cat([seq, nxt[:, None]], dim=1)
        tokens = torch.stack(out, dim=1)
        return F.pad(tokens, (0, self.max_tokens - tokens.shape[1]), value=EOS)
