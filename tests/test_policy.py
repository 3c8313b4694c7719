"""The policy network: streaming equals parallel, top-k forward and straight-through backward."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from halo_policy.models import batch_keys as K
from halo_policy.models.attention import TopKAttention, build_attention
from halo_policy.models.policy import HaloPolicy, PolicyConfig

C, N_TOK, FEAT, STRIDE, A, P = 2, 4, 16, 8, 4, 8


def tiny_config(**kw) -> PolicyConfig:
    base = dict(d_model=32, n_heads=4, n_local_layers=2, n_retrieval_layers=2, window=6, k=3, horizon=8,
                feature_dim=FEAT, n_tokens=N_TOK, dropout=0.0, text_buckets=64)
    return PolicyConfig(**(base | kw))


def random_episode_batch(B=2, F_=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    valid = torch.ones(B, F_, dtype=torch.bool)
    valid[1, F_ - 2:] = False  # a shorter second episode
    features, proprio = torch.randn(B, F_, C, N_TOK, FEAT, generator=g), torch.randn(B, F_, P, generator=g)
    return {
        K.FEATURES: features, K.QUERY_FEATURES: features,
        K.PROPRIO: proprio, K.QUERY_PROPRIO: proprio,
        K.STRIDE_ACTIONS: torch.randn(B, F_, STRIDE, A, generator=g),
        K.FRAME_VALID: valid,
        K.TEXT: torch.randint(0, 1000, (B, 7), generator=g),
        K.TEXT_MASK: torch.ones(B, 7, dtype=torch.bool),
        K.QUERY_STRIDES: torch.arange(F_).expand(B, F_).clone(),
        K.QUERY_STEPS: torch.arange(F_).expand(B, F_).clone() * STRIDE,
        K.TARGET_ACTIONS: torch.randn(B, F_, 8, A, generator=g),
        K.TARGET_MASK: valid[:, :, None].expand(B, F_, 8).clone(),
    }


def parallel_readouts(policy, batch):
    """The action chunks the parallel pass predicts at every query stride (env units)."""
    outs = {}

    def hook(module, args, out):
        outs["pred"] = out

    h = policy.action_head.register_forward_hook(hook)
    policy(batch)
    h.remove()
    c = policy.config
    return outs["pred"].unflatten(-1, (c.horizon, c.action_dim)) * policy.action_std + policy.action_mean


@pytest.mark.parametrize("attention,options", [
    ("topk", {}), ("full", {}), ("none", {}), ("window", {}), ("strided", {}), ("hierarchical", {}),
    ("gated", {}), ("pooled", {}), ("lstm", {}), ("mamba", {}), ("merged", {}),
    ("topk", dict(action_entries=False, use_time=False, use_velocity=False)),
    ("topk", dict(memory_proprio=False)),
    ("topk", dict(keypoints=0, token_positions=False)),
    *((a, dict(rotary_time=True)) for a in ("topk", "full", "window", "hierarchical", "gated", "pooled", "lstm")),
])
def test_streaming_equals_parallel(attention, options):
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(attention=attention, **options)).eval()
    policy.set_normalization(torch.zeros(A), torch.ones(A) * 0.5, torch.ones(P) * 0.1, torch.ones(P) * 2)
    batch = random_episode_batch()
    with torch.no_grad():
        parallel = parallel_readouts(policy, batch)  # (B, F, H, A)
    b = 0  # stream the first episode step by step
    policy.reset()
    for s in range(batch[K.PROPRIO].shape[1]):
        obs = {K.FEATURES: batch[K.FEATURES][b:b + 1, s], K.PROPRIO: batch[K.PROPRIO][b:b + 1, s],
               K.TEXT: batch[K.TEXT][b:b + 1], K.TEXT_MASK: batch[K.TEXT_MASK][b:b + 1],
               K.ACTIONS_SINCE: batch[K.STRIDE_ACTIONS][b:b + 1, s - 1] if s else None}
        chunk = policy.predict_action_chunk(obs)
        torch.testing.assert_close(chunk[0], parallel[b, s], atol=2e-5, rtol=1e-4)
    assert policy.state.num_entries == (batch[K.PROPRIO].shape[1] - 1) * policy.config.entries_per_stride


@pytest.mark.parametrize("attention", ["topk", "full", "lstm", "merged"])
def test_queries_between_strides_equal_the_parallel_pass_and_write_nothing(attention):
    """A query `offset` steps after a stride query (closed-loop replanning) sees the memory that
    stride query left, like a training query at step 8s + offset; the stride queries that follow
    are unchanged."""
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(attention=attention)).eval()
    policy.set_normalization(torch.zeros(A), torch.ones(A) * 0.5, torch.ones(P) * 0.1, torch.ones(P) * 2)
    batch = random_episode_batch()
    offset = 3
    between = random_episode_batch(seed=1)  # other observations, at steps 8s + 3
    shifted = {**batch, K.QUERY_FEATURES: between[K.FEATURES], K.QUERY_PROPRIO: between[K.PROPRIO],
               K.QUERY_STEPS: batch[K.QUERY_STEPS] + offset}
    with torch.no_grad():
        at_strides, in_between = parallel_readouts(policy, batch), parallel_readouts(policy, shifted)
    b = 0
    policy.reset()
    with pytest.raises(ValueError, match="stride query first"):
        policy.predict_action_chunk({K.FEATURES: batch[K.FEATURES][:1, 0], K.PROPRIO: batch[K.PROPRIO][:1, 0],
                                     K.TEXT: batch[K.TEXT][:1], K.TEXT_MASK: batch[K.TEXT_MASK][:1]}, offset=offset)
    for s in range(batch[K.PROPRIO].shape[1]):
        text = {K.TEXT: batch[K.TEXT][b:b + 1], K.TEXT_MASK: batch[K.TEXT_MASK][b:b + 1]}
        obs = {K.FEATURES: batch[K.FEATURES][b:b + 1, s], K.PROPRIO: batch[K.PROPRIO][b:b + 1, s],
               K.ACTIONS_SINCE: batch[K.STRIDE_ACTIONS][b:b + 1, s - 1] if s else None} | text
        torch.testing.assert_close(policy.predict_action_chunk(obs)[0], at_strides[b, s], atol=2e-5, rtol=1e-4)
        mid = {K.FEATURES: between[K.FEATURES][b:b + 1, s], K.PROPRIO: between[K.PROPRIO][b:b + 1, s]} | text
        torch.testing.assert_close(policy.predict_action_chunk(mid, offset=offset)[0], in_between[b, s],
                                   atol=2e-5, rtol=1e-4)
    assert policy.state.num_entries == (batch[K.PROPRIO].shape[1] - 1) * policy.config.entries_per_stride
    with pytest.raises(ValueError, match="offset must be in"):
        policy.predict_action_chunk(mid, offset=STRIDE)


def test_switched_off_inputs_have_no_effect():
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(use_velocity=False, use_time=False)).eval()
    batch = random_episode_batch()
    other = {**batch, K.PROPRIO: batch[K.PROPRIO].clone(), K.QUERY_STEPS: batch[K.QUERY_STEPS] + 40}
    other[K.PROPRIO][..., 3:6] += 5.0  # hand velocity
    other[K.QUERY_PROPRIO] = other[K.PROPRIO]
    with torch.no_grad():
        torch.testing.assert_close(parallel_readouts(policy, batch), parallel_readouts(policy, other))
        other[K.PROPRIO][..., 0] += 1.0  # hand position still counts
        assert not torch.allclose(parallel_readouts(policy, batch), parallel_readouts(policy, other))


def test_rotary_time_codes_tell_a_query_the_age_of_entries_but_not_the_clock():
    torch.manual_seed(0)
    batch = random_episode_batch()
    later = {**batch, K.QUERY_STEPS: batch[K.QUERY_STEPS] + 40}  # the same queries asked 40 steps later
    with torch.no_grad():
        reactive = HaloPolicy(tiny_config(rotary_time=True, use_memory=False)).eval()
        torch.testing.assert_close(parallel_readouts(reactive, batch), parallel_readouts(reactive, later))
        clocked = HaloPolicy(tiny_config(use_memory=False)).eval()  # additive codes: the step shows
        assert not torch.allclose(parallel_readouts(clocked, batch), parallel_readouts(clocked, later))
        policy = HaloPolicy(tiny_config(rotary_time=True)).eval()  # with memory: 40 steps older entries
        assert not torch.allclose(parallel_readouts(policy, batch), parallel_readouts(policy, later))


def test_memory_without_proprio_ignores_past_hand_states_but_not_the_current_one():
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(memory_proprio=False)).eval()
    batch = random_episode_batch()
    past = {**batch, K.PROPRIO: batch[K.PROPRIO] + 3.0}  # the entries' hand states; queries keep theirs
    with torch.no_grad():
        torch.testing.assert_close(parallel_readouts(policy, batch), parallel_readouts(policy, past))
        now = {**batch, K.QUERY_PROPRIO: batch[K.QUERY_PROPRIO] + 3.0}
        assert not torch.allclose(parallel_readouts(policy, batch), parallel_readouts(policy, now))


def test_memory_changes_the_prediction_and_no_memory_ignores_it():
    torch.manual_seed(0)
    batch = random_episode_batch()
    other = {**batch, K.FEATURES: batch[K.FEATURES].clone()}
    other[K.FEATURES][:, :3] = torch.randn_like(other[K.FEATURES][:, :3])  # change only early frames
    other[K.QUERY_FEATURES] = other[K.FEATURES]
    for use_memory, should_differ in ((True, True), (False, False)):
        policy = HaloPolicy(tiny_config(use_memory=use_memory)).eval()
        with torch.no_grad():
            a, b = parallel_readouts(policy, batch), parallel_readouts(policy, other)
        late = slice(6, 9)  # queries long after the change: only memory carries it
        assert (not torch.allclose(a[:, late], b[:, late], atol=1e-6)) == should_differ


def topk_inputs(seed=0, Lq=3, N=10, d=16, heads=2):
    g = torch.Generator().manual_seed(seed)
    attn = build_attention("topk", d_model=d, n_heads=heads, k=3)
    x = torch.randn(1, Lq, d, generator=g)
    mem = torch.randn(1, N, d, generator=g, requires_grad=True)
    return attn, x, mem


def test_topk_forward_equals_attention_restricted_to_the_top_k():
    attn, x, mem = topk_inputs()
    own = torch.ones(3, 3, dtype=torch.bool)
    visible = torch.ones(1, 3, 10, dtype=torch.bool)
    mk, mv = attn.memory_kv(mem)
    out = attn(x, own, mk, mv, visible)
    # reference: per head, keep only the 3 most cosine-similar entries, then ordinary softmax
    q = attn.split(attn.q(x))
    ko, vo = attn.memory_kv(x)
    scale = attn.log_scale.exp()
    sims = torch.einsum("bhqd,bhkd->bhqk", F.normalize(q, dim=-1), F.normalize(mk, dim=-1))
    top = sims.topk(3, dim=-1).indices
    ref = []
    for h in range(2):
        rows = []
        for i in range(3):
            keys = torch.cat([mk[0, h, top[0, h, i]], ko[0, h]])
            vals = torch.cat([mv[0, h, top[0, h, i]], vo[0, h]])
            w = (F.normalize(q[0, h, i], dim=-1) @ F.normalize(keys, dim=-1).T * scale[h, 0, 0]).softmax(-1)
            rows.append(w @ vals)
        ref.append(torch.stack(rows))
    ref = torch.stack(ref)[None].transpose(1, 2).reshape(1, 3, -1)
    torch.testing.assert_close(out, attn.out(ref), atol=1e-5, rtol=1e-5)


def test_topk_keys_outside_the_selection_receive_gradient():
    attn, x, mem = topk_inputs()
    own = torch.ones(3, 3, dtype=torch.bool)
    visible = torch.ones(1, 3, 10, dtype=torch.bool)
    mk, mv = attn.memory_kv(mem)
    mk.retain_grad()
    attn(x, own, mk, mv, visible).square().sum().backward()
    q = attn.split(attn.q(x))
    chosen = torch.zeros(1, 2, 10, dtype=torch.bool)
    idx = TopKAttention.selected_entries(attn, q, mk, visible)  # (1, H, Lq, k)
    for h in range(2):
        chosen[0, h, idx[0, h].flatten()] = True
    outside = ~chosen
    assert outside.any()
    grad_norm = mk.grad.norm(dim=-1)  # (1, H, N)
    assert (grad_norm[outside] > 0).all(), "straight-through: every visible key must get gradient"


def test_unknown_attention_name_is_refused():
    with pytest.raises(ValueError, match="window_of_doom"):
        tiny_config(attention="window_of_doom")


def test_binary_action_dims_are_executed_as_signs():
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(binary_actions=[3])).eval()
    batch = random_episode_batch()
    obs = {K.FEATURES: batch[K.FEATURES][:1, 0], K.PROPRIO: batch[K.PROPRIO][:1, 0],
           K.TEXT: batch[K.TEXT][:1], K.TEXT_MASK: batch[K.TEXT_MASK][:1]}
    chunk = policy.predict_action_chunk(obs)
    assert set(chunk[..., 3].unique().tolist()) <= {-1.0, 1.0}
    assert len(chunk[..., 0].unique()) > 2  # the others stay continuous
    with pytest.raises(ValueError, match="binary_actions"):
        tiny_config(binary_actions=[4])


@pytest.mark.parametrize("name,expected", [
    ("window", [6, 7, 8]),  # the k = 3 newest of the 9 visible entries
    ("strided", [0, 3, 6]),  # evenly spaced, from the oldest
])
def test_window_and_strided_select_k_of_the_visible_entries(name, expected):
    att = build_attention(name, d_model=8, n_heads=2, k=3)
    visible = torch.zeros(1, 1, 2, 12, dtype=torch.bool)
    visible[..., 0, :9] = True  # query 0 sees 9 entries
    visible[..., 1, :2] = True  # query 1 sees 2 (fewer than k: both)
    q, k = torch.randn(1, 2, 2, 4), torch.randn(1, 2, 12, 4)
    sel = att.select(q, k, visible) & visible
    assert torch.nonzero(sel[0, 0, 0]).flatten().tolist() == expected
    assert torch.nonzero(sel[0, 0, 1]).flatten().tolist() == [0, 1]


def test_hierarchical_attends_inside_the_best_segments_only():
    att = build_attention("hierarchical", d_model=8, n_heads=1, k=4)  # one segment of 4
    visible = torch.ones(1, 1, 1, 12, dtype=torch.bool)
    q = torch.ones(1, 1, 1, 8)
    keys = torch.zeros(1, 1, 12, 8)
    keys[..., 4:8, :] = 1.0  # the second segment matches the query
    sel = att.select(q, keys, visible)
    assert torch.nonzero(sel[0, 0, 0]).flatten().tolist() == [4, 5, 6, 7]


def test_keyframe_memory_streams_like_the_parallel_pass_and_ignores_other_frames():
    """hand_designed: retrieval sees keyframe entries only. Streaming equals the parallel pass, and
    changing a non-keyframe older than the local window changes nothing."""
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(attention="full", keyframes_only=True, window=3)).eval()
    policy.set_normalization(torch.zeros(A), torch.ones(A), torch.zeros(P), torch.ones(P))
    batch = random_episode_batch()
    F_ = batch[K.PROPRIO].shape[1]
    keys = torch.zeros(2, F_, dtype=torch.bool)
    keys[:, 0] = keys[:, 4] = True
    batch[K.FRAME_KEY] = keys
    with torch.no_grad():
        parallel = parallel_readouts(policy, batch)
    policy.reset()
    for s in range(F_):
        obs = {K.FEATURES: batch[K.FEATURES][:1, s], K.PROPRIO: batch[K.PROPRIO][:1, s],
               K.TEXT: batch[K.TEXT][:1], K.TEXT_MASK: batch[K.TEXT_MASK][:1], K.KEYFRAME: keys[:1, s],
               K.ACTIONS_SINCE: batch[K.STRIDE_ACTIONS][:1, s - 1] if s else None}
        torch.testing.assert_close(policy.predict_action_chunk(obs)[0], parallel[0, s], atol=2e-5, rtol=1e-4)
    changed = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    changed[K.FEATURES][:, 1] += 5.0  # frame 1: no keyframe, and out of the last query's local window
    with torch.no_grad():
        again = parallel_readouts(policy, changed)
    torch.testing.assert_close(again[:, -1], parallel[:, -1])
    with pytest.raises(ValueError, match="keyframe"):
        policy.reset()
        policy.predict_action_chunk({k: v for k, v in obs.items() if k != K.KEYFRAME})


def test_keyframe_rule_marks_changes_and_events():
    import numpy as np

    from halo_policy.envs.keyframes import KeyframeTracker, keyframes

    pixels = np.zeros((4, 2, 3), int)
    pixels[0, 0, 0] = pixels[1, 0, 0] = 10  # object 0 seen in frames 0, 1
    pixels[2, 1, 1] = 10  # object 1 in frame 2 (a change)
    pixels[3, 1, 1] = 10  # frame 3: same as frame 2, but an event happened at step 20
    steps = np.array([0, 8, 16, 24])
    flags = keyframes(pixels, steps, [20])
    assert flags.tolist() == [True, False, True, True]
    tracker = KeyframeTracker()
    assert [tracker(p, int(s), [20]) for p, s in zip(pixels, steps)] == flags.tolist()


def test_token_merging_keeps_k_slots_and_merges_the_most_similar_neighbours():
    att = build_attention("merged", d_model=4, n_heads=1, k=2)
    k = torch.tensor([[1.0, 0, 0, 0], [0.9, 0.1, 0, 0], [0, 0, 1.0, 0]])[None]  # (H=1, N=3, dh=4)
    v = torch.tensor([[1.0, 0, 0, 0], [3.0, 0, 0, 0], [0, 0, 5.0, 0]])[None]
    snaps = att._merged(k, v, [2, 3])
    assert snaps[2][0].shape[1] == 2  # within budget: nothing merged
    keys, vals = snaps[3]
    assert keys.shape[1] == 2  # entries 0 and 1 (alike) merged, entry 2 kept
    torch.testing.assert_close(vals[0, 0], torch.tensor([2.0, 0, 0, 0]))
    torch.testing.assert_close(vals[0, 1], v[0, 2])


def test_object_centric_memory_streams_like_the_parallel_pass():
    """sam2act_pp: the memory's camera entries come from object centres, not image features; changing
    a past frame's image features (outside the local window's reach) changes nothing."""
    torch.manual_seed(0)
    policy = HaloPolicy(tiny_config(attention="full", memory_input="objects", memory_input_dim=9)).eval()
    policy.set_normalization(torch.zeros(A), torch.ones(A), torch.zeros(P), torch.ones(P))
    batch = random_episode_batch()
    F_ = batch[K.PROPRIO].shape[1]
    batch[K.MEMORY_INPUT] = torch.rand(2, F_, C, 9)
    with torch.no_grad():
        parallel = parallel_readouts(policy, batch)
    policy.reset()
    for s in range(F_):
        obs = {K.FEATURES: batch[K.FEATURES][:1, s], K.PROPRIO: batch[K.PROPRIO][:1, s],
               K.TEXT: batch[K.TEXT][:1], K.TEXT_MASK: batch[K.TEXT_MASK][:1], K.MEMORY_INPUT_NOW: batch[K.MEMORY_INPUT][:1, s],
               K.ACTIONS_SINCE: batch[K.STRIDE_ACTIONS][:1, s - 1] if s else None}
        torch.testing.assert_close(policy.predict_action_chunk(obs)[0], parallel[0, s], atol=2e-5, rtol=1e-4)
    changed = dict(batch)
    changed[K.FEATURES] = batch[K.FEATURES].clone()
    changed[K.FEATURES][:, 0] += 5.0  # frame 0's images: only ever a query's own observation
    with torch.no_grad():
        again = parallel_readouts(policy, changed)
    torch.testing.assert_close(again[:, 1:], parallel[:, 1:])


def test_spatial_keypoints_read_where_a_token_lights_up():
    from halo_policy.models.encoders import SpatialKeypoints

    torch.manual_seed(0)
    kp = SpatialKeypoints(FEAT, 8, n_tokens=9, num_cameras=1, keypoints=1)
    with torch.no_grad():  # keypoint 0 scores feature 0 of each token, sharply
        kp.score[0][1].weight.zero_()
        kp.score[0][1].weight[0, 0] = 50.0
        kp.score[0][1].bias.zero_()
    coords = {}
    kp.out[0].register_forward_hook(lambda m, args, out: coords.update(xy=args[0]))
    for place, expected in ((0, (-1.0, -1.0)), (5, (1.0, 0.0)), (7, (0.0, 1.0))):  # row-major on a 3x3 grid
        tokens = torch.zeros(1, 9, FEAT)
        tokens[0, place, 0] = 1.0
        tokens[0, :, 1] = torch.randn(9)  # LayerNorm needs some spread; feature 1 carries no score
        kp(tokens, 0)
        torch.testing.assert_close(coords["xy"][0], torch.tensor(expected), atol=0.05, rtol=0)
    with pytest.raises(ValueError, match="square token grid"):
        SpatialKeypoints(FEAT, 8, n_tokens=6, num_cameras=1, keypoints=2)


def test_runs_saved_before_the_pooling_options_load_without_them():
    saved = tiny_config().to_dict()
    for added in ("token_positions", "keypoints"):
        saved.pop(added)
    old = PolicyConfig.from_saved(saved)
    assert old.token_positions is False and old.keypoints == 0
    policy = HaloPolicy(old)
    assert policy.pool.positions is None and policy.keypoints is None


def test_runs_saved_with_a_removed_option_load_where_it_was_off_and_are_refused_where_it_was_on():
    from halo_policy.models.config import REMOVED_OPTIONS

    saved = tiny_config().to_dict()
    # as older runs saved them (JSON: tuples as lists); a setting of a switched-off option is any value
    off = saved | {"text_tokens": 1, "memory_dropout": 0.0, "entry_deltas": False, "text_layers": 0,
                   "object_dim": 0, "pixel_keypoints": 0, "pixel_size": 32, "box_reader": False,
                   "box_reader_iters": 1500, "box_reader_shift": 8, "box_reader_size": 0,
                   "box_reader_objects": [], "box_reader_stems": [], "box_copy": False, "box_relation": False}
    assert set(off) - set(saved) == set(REMOVED_OPTIONS)
    assert PolicyConfig.from_saved(off) == PolicyConfig.from_saved(saved)
    assert PolicyConfig.from_saved(off | {"pixel_size": 16, "box_reader_objects": ["cube0"]}) == PolicyConfig.from_saved(saved)
    for name, on in (("text_tokens", 4), ("memory_dropout", 0.5), ("entry_deltas", True), ("text_layers", 1),
                     ("object_dim", 9), ("pixel_keypoints", 4), ("box_reader", True), ("box_copy", True),
                     ("box_relation", True)):
        with pytest.raises(ValueError, match=f"trained with {name}, an option removed .*docs/experiments/"):
            PolicyConfig.from_saved(off | {name: on})


def test_a_run_saved_with_a_field_this_version_lacks_names_it():
    with pytest.raises(ValueError, match="does not know: box_copy_digits"):
        PolicyConfig.from_saved(tiny_config().to_dict() | {"box_copy_digits": False})


def test_keypoints_default_on_square_grids_and_off_elsewhere():
    from halo_policy.models.registry import policy_config

    assert policy_config("halo", feature_dim=FEAT, n_tokens=16).keypoints == 32
    assert policy_config("halo", feature_dim=FEAT, n_tokens=197).keypoints == 0  # a ViT's grid plus CLS
    with pytest.raises(ValueError, match="keypoints=0"):
        HaloPolicy(tiny_config(n_tokens=6, keypoints=4))


def test_switches_given_as_text_are_parsed_or_refused():
    """`--policy-option use_velocity=False` once reached the config as the string "False", which is
    truthy, and trained with the velocity on; now it parses to False, and a string is refused."""
    from halo_policy.stages import parse_options

    assert parse_options(["use_velocity=False", "keypoints=0", "attention=full"], "--policy-option") == \
        {"use_velocity": False, "keypoints": 0, "attention": "full"}
    assert tiny_config(**parse_options(["use_velocity=False"], "x")).use_velocity is False
    with pytest.raises(ValueError, match="use_velocity must be true or false, got 'False'"):
        tiny_config(use_velocity="False")


@pytest.mark.parametrize("option, needle", [
    ("k=abc", "PolicyConfig.k must be a whole number, got 'abc'"),
    ("k=2.5", "PolicyConfig.k must be a whole number, got 2.5"),
    ("window=null", "PolicyConfig.window must be a whole number, got None"),
    ("dropout=abc", "PolicyConfig.dropout must be a number, got 'abc'"),
    ("attention=3", "PolicyConfig.attention must be text, got 3"),
])
def test_a_policy_option_of_the_wrong_type_is_one_clear_error(option, needle):
    from halo_policy.stages import parse_options

    with pytest.raises(ValueError) as error:
        tiny_config(**parse_options([option], "--policy-option"))
    assert str(error.value) == needle


def test_a_training_option_of_the_wrong_type_is_one_clear_error():
    from halo_policy.train.loop import TrainConfig

    with pytest.raises(ValueError, match="TrainConfig.batch_size must be a whole number, got 2.5"):
        TrainConfig(batch_size=2.5)
    assert TrainConfig(lr=1).lr == 1  # a float field takes a whole number


def test_recurrent_memories_start_as_their_authors_initialise_them():
    """The LSTM's forget gate starts at bias 1; Mamba's step sizes start log-uniform in [1e-3, 1e-1]
    (its slowest state keeps 0.90-0.999 of itself per entry, not 0.48)."""
    import math

    from halo_policy.models.recurrent import LSTMMemory, MambaMemory

    torch.manual_seed(0)
    d = 64
    lstm = LSTMMemory(d, 4).lstm
    forget = lstm.bias_ih_l0[d:2 * d] + lstm.bias_hh_l0[d:2 * d]
    torch.testing.assert_close(forget, torch.ones(d))
    mamba = MambaMemory(d, 4)
    assert mamba.dt_rank == math.ceil(d / 16)
    dt = torch.nn.functional.softplus(mamba.dt_proj.bias)  # the step size of an input whose projection is 0
    assert 1e-3 * 0.999 <= float(dt.min()) and float(dt.max()) <= 1e-1 * 1.001
    slowest = torch.exp(-dt[:, None] * mamba.A_log.exp()).max()
    assert 0.90 <= float(slowest) < 1.0
