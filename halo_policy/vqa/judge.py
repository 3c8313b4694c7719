"""Stage (iii) offline: score each pair 1-5 for task alignment, correctness and memory dependence.

The rubric follows the paper's filtering prompt, with one change the issue asks for: a question the
query frame alone answers is rejected (score 2), not kept at 3.

=====  ==========================================================================================
score  when
=====  ==========================================================================================
5      correct, task-relevant, and what it asks about is out of view at the query frame (or past)
4      correct, task-relevant, asks about something in view now but changed since (partly memory)
2      "N/A", about a distractor, or answerable from the query frame's annotations alone
2      answerable from the question alone: across the dataset, one answer is right, as
       `halo eval-vqa` scores answers, for at least :data:`BLIND_SHARE` of the pairs that ask the
       same question (`judge_question_priors`)
1      the answer disagrees with the ground truth recomputed from the annotations
=====  ==========================================================================================

Pairs scoring >= :data:`KEEP_SCORE` are kept. The question-prior rule is a dataset-level pass: a
question whose answer never varies teaches a text head nothing about the history, and in co-training
it would let the head answer without retrieving anything. "Right" is the evaluation's rule
(`answer_matches`: overlap for time frames, IoU >= 0.5 for boxes, exact otherwise), not exact
equality: "frames 3-4" also answers a question whose truth is "frames 4-5", so a guess that overlaps
most episodes' intervals gives the question away as surely as a constant answer.
"""

from __future__ import annotations

from dataclasses import dataclass

from halo_policy.vqa.describe import EpisodeDescription
from halo_policy.vqa.families import (NA, Question, format_events, memory_dependence, parse_answer, truth,
                                      values_match)
from halo_policy.vqa.tasks import TaskProfile

KEEP_SCORE = 3
BLIND_SHARE = 0.8  # one answer in this share of a question's episodes: the question gives it away
BLIND_MIN_EPISODES = 5  # fewer episodes than this: too few to tell


@dataclass(frozen=True)
class Judgement:
    score: int
    reason: str

    @property
    def kept(self) -> bool:
        return self.score >= KEEP_SCORE


def judge_pair(desc: EpisodeDescription, profile: TaskProfile, q: Question, query_frame: int,
               answer: str) -> Judgement:
    """Check ``answer`` (the text, as a model would read it) against the truth recomputed for ``q``."""
    if answer.strip().upper() == NA:
        return Judgement(2, "N/A: nothing to remember at this frame")
    try:
        stated = parse_answer(q.answer_type, answer)
    except ValueError:
        return Judgement(1, "the answer is not of the question's type")
    expected = truth(desc, q)
    if q.answer_type == "object":
        expected = None if expected is None else profile.object_words(expected).lower()
    elif q.answer_type == "events":
        expected = None if expected is None else format_events(expected).lower()
    if stated != expected:  # exact: our own answers must state the truth, not approximate it
        return Judgement(1, "the answer disagrees with the annotations")
    distractors = [o for o in q.objects if not profile.relevant(o)]
    if distractors:
        return Judgement(2, f"about a distractor ({', '.join(distractors)}), not useful for the task")
    dependence = memory_dependence(desc, q, query_frame)
    if dependence == 0:
        return Judgement(2, "answerable from the query frame alone")
    if dependence == 1:
        return Judgement(4, "correct; partly memory-dependent (in view now, changed since)")
    return Judgement(5, "correct, task-relevant, memory-dependent")


def judge_question_priors(records) -> int:
    """Score 2 every kept pair whose exact question a blind guess answers (see the table above):
    asked in at least :data:`BLIND_MIN_EPISODES` episodes, and one of its answers right for at least
    :data:`BLIND_SHARE` of its kept pairs. Changes `records` in place; returns how many were dropped."""
    from collections import Counter, defaultdict

    answers: dict[str, Counter] = defaultdict(Counter)
    episodes: dict[str, set] = defaultdict(set)
    types: dict[str, str] = {}
    for r in records:
        if r.kept:
            answers[r.question][r.answer] += 1
            episodes[r.question].add(r.episode)
            types[r.question] = r.answer_type
    blind = {q for q, c in answers.items() if len(episodes[q]) >= BLIND_MIN_EPISODES
             and best_guess_hits(types[q], c) >= BLIND_SHARE * sum(c.values())}
    dropped = 0
    for r in records:
        if r.kept and r.question in blind:
            r.score, r.kept, r.reason = 2, False, "answerable from the question alone (one answer dominates)"
            dropped += 1
    return dropped


def best_guess_hits(answer_type: str, counts) -> int:
    """How many of the answers (a Counter of answer strings) the best single one of them gets right
    under `values_match`: the score of the strongest blind guess among the answers seen."""
    if answer_type not in ("box", "boxes", "frames"):
        return max(counts.values())
    values = {}
    for answer in counts:
        try:
            values[answer] = parse_answer(answer_type, answer)
        except ValueError:  # unparsable (an LLM's pair): only the same string matches it
            pass

    def hits(guess: str) -> int:
        if guess not in values:
            return counts[guess]
        return sum(n for a, n in counts.items()
                   if a == guess or (a in values and values_match(answer_type, values[guess], values[a])))

    return max(hits(a) for a in counts)
