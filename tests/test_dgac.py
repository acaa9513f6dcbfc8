"""DGAC (paper Alg. 1): retrieval, selection, candidate composition and the TorchRL transform contract."""

from __future__ import annotations

import math

import numpy as np

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs.transforms import Compose

from dgacrl import keys
from dgacrl.dgac import SELECTIONS, DGACConfig, DGACTransform, valid_selections
from dgacrl.dgac import candidates as C
from dgacrl.dgac import frame as F
from dgacrl.dgac import retrieval as R
from dgacrl.dgac import selection as S
from dgacrl.models.synthetic import synthetic_windows
from tests.model_helpers import TINY, tiny_models

OPEN = dict(delta_v=float("inf"), delta_s=0.0)  # every state with a same-instruction reference is recoverable


@pytest.fixture(scope="module")
def models():
    return tiny_models()[0]


@pytest.fixture(scope="module")
def data():
    """(D_succ windows [40], failed windows [10]), one instruction so every failed state has references."""
    succ = synthetic_windows(TINY, 40, seed=3, n_real_tokens=2)
    fail = synthetic_windows(TINY, 10, seed=4, n_real_tokens=2)
    succ[keys.INSTRUCTION_ID].zero_()
    fail[keys.INSTRUCTION_ID].zero_()
    return succ, fail


def make(models, succ, **cfg):
    cfg = {"n_candidates": 6, "batch_size": 4, **cfg}
    return DGACTransform(models["policy"], models["dynamics"], models["value"], DGACConfig(**cfg)).set_reference(succ)


# --- retrieval (Eq. retrieval) -------------------------------------------------------------------------
def test_value_topk_picks_the_k_closest_values():
    g = torch.Generator().manual_seed(0)
    v_bank, v_query = torch.rand(50, generator=g) * 2 - 1, torch.rand(7, generator=g) * 2 - 1
    idx = R.value_topk(v_query, v_bank, 5)
    assert idx.shape == (7, 5)
    gaps = (v_bank[None] - v_query[:, None]).abs()
    for b in range(7):
        assert set(idx[b].tolist()) == set(gaps[b].argsort()[:5].tolist())
        assert torch.all(gaps[b, idx[b]].diff() >= 0)  # closest first
    assert R.value_topk(v_query, v_bank[:3], 8).shape == (7, 3)  # k is capped at M


def test_value_topk_ranks_other_instructions_last():
    v_bank = torch.tensor([0.0, 0.01, 0.5, 0.9])
    bank_group = torch.tensor([1, 1, 0, 0])
    idx = R.value_topk(torch.tensor([0.0]), v_bank, 3, torch.tensor([0]), bank_group)
    assert idx[0, :2].tolist() == [2, 3]  # the same-instruction states, despite larger value gaps
    assert not R.same_group(torch.tensor([0]), bank_group, idx)[0, 2]


def test_identical_states_have_similarity_one_and_distance_lowers_it(data):
    succ, _ = data
    geo = R.make_geometric(sigma_s=0.05)
    f = geo.features(succ[:4])
    assert torch.equal(geo.score(f, f[:, None]), torch.ones(4, 1))
    moved = succ[:4].clone()
    moved[keys.TOKENS][..., 0] += 0.05  # every real object 5 cm along x: d = 0.05 m
    sim = geo.score(f, geo.features(moved)[:, None])
    torch.testing.assert_close(sim, torch.full((4, 1), math.exp(-1.0)))
    moved[keys.WRIST][..., [0, 10]] += 0.05  # both wrists 5 cm too: d = 0.1 m
    torch.testing.assert_close(geo.score(f, geo.features(moved)[:, None]), torch.full((4, 1), math.exp(-2.0)))
    other = succ[:4].clone()
    other[keys.TOKEN_MASK][:, -1] = True  # a token real in one state only: not corresponding scenes
    assert torch.all(geo.score(f, geo.features(other)[:, None]) == 0)


def test_embedding_similarity_uses_the_value_feature(models, data):
    succ, _ = data
    emb = R.make_embedding()
    f = emb.features(succ[:5], models["value"])
    assert f["embedding"].shape == (5, models["value"].cfg.width)
    torch.testing.assert_close(emb.score(f, f[:, None]), torch.ones(5, 1))
    assert torch.all(emb.score(f, f[torch.tensor([[1], [2], [3], [4], [0]])]) <= 1)
    with pytest.raises(ValueError, match="state_embedding"):
        emb.features(succ[:2], None)
    with pytest.raises(ValueError, match="valid: \\['embedding', 'geometric', 'relative'\\]"):
        R.make_similarity("cosine")


def test_different_instruction_is_never_recoverable(models, data):
    succ, fail = data
    other = succ.clone()
    other[keys.INSTRUCTION_ID].fill_(1)
    dgac = make(models, other, **OPEN)
    out = dgac(fail.clone())
    assert not out[keys.RECOVERABLE].any() and not out[keys.REPAIRED].any()
    assert torch.all(out[keys.RETRIEVED_INDEX] == R.NO_REFERENCE) and torch.all(out[keys.SIMILARITY] == 0)
    assert torch.equal(out[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])


def test_thresholds_gate_recoverability_exactly():
    gap, sim = torch.tensor([0.2, 0.2, 0.2000001, 0.1, float("nan")]), torch.tensor([0.5, 0.4999, 0.5, 1.0, 1.0])
    assert R.recoverable(gap, sim, delta_v=0.2, delta_s=0.5).tolist() == [True, False, False, True, False]
    valid = torch.tensor([True, True, True, False, True])
    assert R.recoverable(gap, sim, 0.2, 0.5, valid).tolist() == [True, False, False, False, False]


def test_transform_thresholds_gate_on_the_retrieved_reference(models, data):
    succ, fail = data
    bank = torch.cat([succ, fail[:3]])  # the first 3 failed states are also in D_succ: sim = 1, gap ~ 0
    out = make(models, bank, delta_v=1e-5, delta_s=1.0)(fail.clone())  # (V is batch-size dependent to ~1e-7)
    assert out[keys.REPAIRED].tolist() == [True] * 3 + [False] * 7
    assert out[keys.RETRIEVED_INDEX][:3].tolist() == [40, 41, 42]
    assert torch.all(out[keys.SIMILARITY][:3] == 1) and torch.all(out[keys.VALUE_GAP][:3] < 1e-5)
    ref = make(models, bank, **OPEN)(fail.clone())
    dv = float(ref[keys.VALUE_GAP][5])  # delta_v exactly at one state's gap admits it
    gated = make(models, bank, delta_v=dv, delta_s=0.0)(fail.clone())
    assert torch.equal(gated[keys.RECOVERABLE], ref[keys.VALUE_GAP] <= dv) and gated[keys.RECOVERABLE][5]


# --- selection (V1-V5) -----------------------------------------------------------------------------------
def test_selectors_pick_by_rank():
    v = torch.tensor([[0.3, -1.0, 2.0, 0.5], [4.0, 3.0, 2.0, 1.0]])
    assert S.select_max(v).tolist() == [2, 0] and S.select_min(v).tolist() == [1, 3]
    assert S.select_median(v).tolist() == [0, 2]  # rank (N - 1) // 2 = 1 in ascending order
    assert S.select_random(v, torch.tensor([0.0, 0.99])).tolist() == [0, 3]
    assert valid_selections() == ["max", "random", "median", "min", "reference", "none"]
    with pytest.raises(ValueError, match="valid: \\['max', 'random', 'median', 'min', 'reference', 'none'\\]"):
        S.get_selector("best")
    with pytest.raises(ValueError, match="valid: "):
        DGACConfig(selection="best")


def test_max_median_min_order_the_chosen_predicted_values(models, data):
    succ, fail = data
    pred = {s: make(models, succ, selection=s, **OPEN)(fail.clone())[keys.PRED_VALUE] for s in SELECTIONS}
    assert torch.all(pred["max"] >= pred["median"]) and torch.all(pred["median"] >= pred["min"])
    assert torch.any(pred["max"] > pred["min"])
    assert torch.all((pred["random"] <= pred["max"]) & (pred["random"] >= pred["min"]))


def test_none_keeps_the_failed_actions(models, data):
    succ, fail = data
    out = make(models, succ, selection="none", **OPEN)(fail.clone())
    assert torch.equal(out[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])
    assert not out[keys.REPAIRED].any() and out[keys.RECOVERABLE].all()  # retrieval still runs (diagnostics)
    assert torch.isnan(out[keys.PRED_VALUE]).all() and torch.isnan(out[keys.VALUE_GAIN]).all()


def test_reference_copies_the_retrieved_chunk(models, data):
    succ, fail = data
    out = make(models, succ, selection="reference", reference_frame="absolute", **OPEN)(fail.clone())
    assert out[keys.REPAIRED].all()
    assert torch.equal(out[keys.ACTION_CHUNK], succ[keys.ACTION_CHUNK][out[keys.RETRIEVED_INDEX]])
    assert torch.equal(out[keys.ORIGINAL_ACTION], fail[keys.ACTION_CHUNK])
    assert torch.isfinite(out[keys.PRED_VALUE]).all()
    # reference_frame="failed": the same chunk, translated so the reference's hand 0 sits on the failed state's
    moved = make(models, succ, selection="reference", reference_frame="failed", **OPEN)(fail.clone())
    ref = succ[moved[keys.RETRIEVED_INDEX]]
    delta = fail[keys.WRIST][:, :3] - ref[keys.WRIST][:, :3]
    torch.testing.assert_close(moved[keys.ACTION_CHUNK],
                               F.translate_window(ref.select(keys.ACTION_CHUNK), delta)[keys.ACTION_CHUNK])


def test_references_candidate_source_moves_the_most_similar_chunks(models, data):
    """``candidate_source="references"``: candidate j of a state is the chunk of its j-th most similar bank frame
    (similarity alone), moved into the reference frame; V(f) then picks among them as among composed ones."""
    succ, fail = data
    t = make(models, succ, candidate_source="references", reference_frame="failed", **OPEN)
    chunks, values, _ = t.candidates(fail, torch.zeros(len(fail), dtype=torch.long))
    assert chunks.shape == (len(fail), 6, *fail[keys.ACTION_CHUNK].shape[1:]) and values.shape == (len(fail), 6)
    sim = t.similarity.score(t.similarity.features(fail, t.value),
                             t.similarity.features(succ, t.value).unsqueeze(0).expand(len(fail), len(succ)))
    top = sim.topk(6, dim=1).indices
    for j in (0, 5):
        ref = succ[top[:, j]]
        delta = fail[keys.WRIST][:, :3] - ref[keys.WRIST][:, :3]
        torch.testing.assert_close(chunks[:, j], F.translate_window(ref.select(keys.ACTION_CHUNK), delta)[keys.ACTION_CHUNK])
    out = t(fail.clone())  # the selection picks the highest V(f) among them
    assert out[keys.REPAIRED].all() and torch.isfinite(out[keys.PRED_VALUE]).all()
    few = make(models, succ[:3], candidate_source="references", reference_frame="failed", **OPEN)  # bank < N: repeated
    got = few.candidates(fail[:2], torch.zeros(2, dtype=torch.long))[0]
    assert got.shape[1] == 6 and torch.equal(got[:, 0], got[:, 3])
    with pytest.raises(ValueError, match="unknown DGAC candidate_source 'mixed'"):
        DGACConfig(candidate_source="mixed")


def test_config_from_schema_carries_every_shared_setting():
    from dgacrl.config import DGACSchema

    s = DGACSchema(n_candidates=5, wrist_pose="command", candidate_source="references", reference_frame="object")
    c = DGACConfig.from_schema(s, seed=3)
    assert (c.n_candidates, c.wrist_pose, c.candidate_source, c.reference_frame, c.seed) == (
        5, "command", "references", "object", 3)


# --- candidate generation (Eq. comp_fm) -----------------------------------------------------------------
def test_composition_weights_lie_in_the_paper_range():
    noise = C.draw_noise(torch.Generator().manual_seed(0), 50, 16, (5, 20), (3, 5), (8, 4))
    assert noise.w_n.shape == (50, 16) and noise.eps_a.shape == (50, 16, 5, 20)
    assert noise.w_n.min() >= 0.1 and noise.w_n.max() <= 1.0 and noise.w_n.std() > 0.2
    one = C.draw_noise(torch.Generator().manual_seed(0), 1, 16, (5, 20), (3, 5), (8, 4))
    assert all(torch.equal(a[:1], b) for a, b in zip(noise, one, strict=True))  # per-state draws
    # the dynamics noise is shared by the candidates of a state: they differ only through their actions
    assert torch.equal(noise.eps_z[:, 0], noise.eps_z[:, 5]) and torch.equal(noise.eps_p[:, 0], noise.eps_p[:, 15])
    assert not torch.equal(noise.eps_z[0], noise.eps_z[1]) and not torch.equal(noise.eps_a[:, 0], noise.eps_a[:, 1])


def test_composition_identity_at_w0_and_w1(models, data):
    succ, fail = data
    pol = models["policy"]
    h_t, h_tilde = pol.encode(fail[:3], indicator=1), pol.encode(succ[:3], indicator=1)
    eps = torch.randn(3, 4, 5, 20, generator=torch.Generator().manual_seed(1))
    flat = eps.reshape(12, 5, 20)
    for w, ctx in ((0.0, h_t), (1.0, h_tilde)):
        a = C.sample_candidates(pol, h_t, h_tilde, torch.full((3, 4), w), eps, steps=4)
        plain = pol.sample(pol.expand_context(ctx, 4), noise=flat, steps=4).reshape(3, 4, 5, 20)
        torch.testing.assert_close(a, plain, atol=1e-5, rtol=1e-5)
    mid = C.sample_candidates(pol, h_t, h_tilde, torch.full((3, 4), 0.5), eps, steps=4)
    assert not torch.allclose(mid, plain)


# --- determinism and batching ---------------------------------------------------------------------------
def _same(a, b):
    for k in (keys.REPAIRED, keys.RECOVERABLE, keys.RETRIEVED_INDEX):
        assert torch.equal(a[k], b[k]), k
    for k in (keys.ACTION_CHUNK, keys.PRED_VALUE, keys.VALUE_GAIN, keys.SIMILARITY):
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5, equal_nan=True)


def test_batched_equals_one_at_a_time(models, data):
    succ, fail = data
    cfg = dict(delta_v=0.5, delta_s=0.0)  # some states are rejected: noise is drawn per recoverable state
    batched = make(models, succ, batch_size=16, **cfg)(fail.clone())
    assert 0 < batched[keys.REPAIRED].sum() < 10
    _same(batched, make(models, succ, batch_size=1, **cfg)(fail.clone()))
    single = make(models, succ, batch_size=16, **cfg)
    _same(batched, torch.cat([single(fail[i : i + 1].clone()) for i in range(10)]))


def test_deterministic_for_a_seed(models, data):
    succ, fail = data
    a, b = make(models, succ, seed=3, **OPEN)(fail.clone()), make(models, succ, seed=3, **OPEN)(fail.clone())
    assert torch.equal(a[keys.ACTION_CHUNK], b[keys.ACTION_CHUNK])
    c = make(models, succ, seed=4, **OPEN)(fail.clone())
    assert not torch.equal(a[keys.ACTION_CHUNK], c[keys.ACTION_CHUNK])
    assert not torch.is_grad_enabled() or not a[keys.ACTION_CHUNK].requires_grad


# --- TorchRL contract -----------------------------------------------------------------------------------
def test_alone_writes_every_output_key_and_leaves_models_as_they_were(models, data):
    succ, fail = data
    models.train()
    try:
        out = make(models, succ, **OPEN)(fail.clone())
        assert all(m.training for m in models.values())
    finally:
        models.eval()
    for k, shape in ((keys.ACTION_CHUNK, (10, 5, 20)), (keys.ORIGINAL_ACTION, (10, 5, 20)), (keys.REPAIRED, (10,)),
                     (keys.PRED_VALUE, (10,)), (keys.VALUE_GAIN, (10,)), (keys.VALUE_GAP, (10,))):
        assert out[k].shape == shape, k
    assert out[keys.REPAIRED].all() and not torch.equal(out[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])
    v_t = models["value"](fail)
    torch.testing.assert_close(out[keys.VALUE_GAIN], out[keys.PRED_VALUE] - v_t, atol=1e-5, rtol=1e-5)


def test_in_compose_and_inverted(models, data):
    succ, fail = data
    alone = make(models, succ, **OPEN)(fail.clone())
    composed = Compose(make(models, succ, **OPEN))
    _same(alone, composed(fail.clone()))
    inv = composed.inv(fail.clone())  # no inverse: nothing is rewritten or added
    assert keys.REPAIRED not in inv.keys() and torch.equal(inv[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])
    spec = Composite({keys.TOKENS: Unbounded(shape=(3, 5))})
    assert composed.transform_observation_spec(spec.clone()) == spec


def test_in_a_replay_buffer_extend_stores_originals_and_sample_relabels(models, data):
    succ, fail = data
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(32), transform=make(models, succ, **OPEN), batch_size=6)
    rb.extend(fail.clone())
    stored = rb.storage.get(torch.arange(10))
    assert keys.REPAIRED not in stored.keys() and torch.equal(stored[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])
    sample = rb.sample()
    idx = sample["index"]
    assert sample[keys.REPAIRED].all()
    assert torch.equal(sample[keys.ORIGINAL_ACTION], fail[keys.ACTION_CHUNK][idx])
    assert not torch.equal(sample[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK][idx])
    assert torch.equal(rb.storage.get(torch.arange(10))[keys.ACTION_CHUNK], fail[keys.ACTION_CHUNK])  # untouched


def test_empty_bank_raises_an_actionable_error(models, data):
    succ, fail = data
    dgac = DGACTransform(models["policy"], models["dynamics"], models["value"])
    with pytest.raises(RuntimeError, match="D_succ is empty: collect or load successful episodes before DGAC"):
        dgac(fail.clone())
    with pytest.raises(ValueError, match="D_succ is empty: collect or load successful episodes before DGAC"):
        dgac.set_reference(succ[:0])
    with pytest.raises(KeyError, match="needs training windows"):
        make(models, succ)(TensorDict({keys.TOKENS: fail[keys.TOKENS]}, batch_size=[10]))


def test_stats_counters_add_up(models, data):
    succ, fail = data
    dgac = make(models, succ, delta_v=0.5, delta_s=0.0)
    outs = [dgac(fail[:6].clone()), dgac(fail[6:].clone()), dgac(fail[:0].clone())]
    st = dgac.stats()
    assert st["failed_states"] == 10
    assert st["recoverable"] == sum(int(o[keys.RECOVERABLE].sum()) for o in outs)
    assert st["repaired"] == sum(int(o[keys.REPAIRED].sum()) for o in outs) == st["recoverable"]
    assert st["seconds"] > 0 and st["corrections_per_s"] == pytest.approx(10 / st["seconds"])
    dgac.reset_stats()
    assert dgac.stats()["failed_states"] == 0


def test_config_validation_messages():
    for bad, match in ((dict(delta_s=1.5), "delta_s must be in \\[0, 1\\]"), (dict(delta_v=-0.1), "delta_v must be"),
                       (dict(w_low=0.5, w_high=0.2), "w_low <= w_high"), (dict(n_candidates=0), "n_candidates"),
                       (dict(policy_steps=0), "policy_steps"), (dict(indicator=3), "indicator"),
                       (dict(similarity="cosine"), "valid: "), (dict(sigma_s=0.0), "sigma_s"),
                       (dict(reference_frame="world"), "valid: \\['failed', 'object', 'absolute'\\]")):
        with pytest.raises(ValueError, match=match):
            DGACConfig(**bad)
    assert DGACConfig(policy_steps=None).policy_steps is None


def test_embedding_similarity_in_the_transform(models, data):
    succ, fail = data
    bank = torch.cat([succ, fail[:2]])
    out = make(models, bank, similarity="embedding", delta_v=1e-5, delta_s=0.999)(fail.clone())
    assert out[keys.REPAIRED][:2].all() and out[keys.RETRIEVED_INDEX][:2].tolist() == [40, 41]


def test_relative_similarity_ignores_where_the_scene_is():
    """'relative': a scene shifted on the table (objects and hand together) is the same situation."""
    import torch
    from tensordict import TensorDict

    from dgacrl import keys
    from dgacrl.dgac.retrieval import make_similarity
    from dgacrl.envs.observation import TOKEN_DIM

    sim = make_similarity("relative", sigma_s=0.05)
    tokens = torch.zeros(1, 3, TOKEN_DIM)
    tokens[0, 0, :3] = torch.tensor([0.5, 0.1, 0.02])
    tokens[0, 1, :3] = torch.tensor([0.4, -0.2, 0.0])
    mask = torch.tensor([[True, True, False]])
    wrist = torch.zeros(1, 20)
    wrist[0, :3] = torch.tensor([0.5, 0.1, 0.2])
    wrist[0, 10:13] = wrist[0, :3]
    q = TensorDict({keys.TOKENS: tokens, keys.TOKEN_MASK: mask, keys.WRIST: wrist}, batch_size=[1])
    shift = torch.tensor([0.1, -0.15, 0.0])
    t2, w2 = tokens.clone(), wrist.clone()
    t2[0, :2, :3] += shift
    w2[0, :3] += shift
    w2[0, 10:13] += shift
    moved = TensorDict({keys.TOKENS: t2, keys.TOKEN_MASK: mask, keys.WRIST: w2}, batch_size=[1])
    fq, fr = sim.features(q), sim.features(moved)
    same = sim.score(fq, fr[:, None])
    assert torch.allclose(same, torch.ones(1, 1))
    w3 = w2.clone()
    w3[0, 2] += 0.05  # the hand 5 cm higher: a different stage
    other = sim.score(fq, sim.features(TensorDict({keys.TOKENS: t2, keys.TOKEN_MASK: mask, keys.WRIST: w3},
                                                  batch_size=[1]))[:, None])
    assert float(other) == pytest.approx(float(torch.exp(torch.tensor(-1.0))), rel=1e-4)
    geo = make_similarity("geometric", sigma_s=0.05)
    assert float(geo.score(geo.features(q), geo.features(moved)[:, None])) < 0.01


# --- the reference frame (issue 10, cause 6) ---------------------------------------------------------------
def test_translate_window_moves_exactly_the_positions(data):
    td = data[1][:4]
    delta = torch.tensor([[0.1, -0.2, 0.3], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-0.5, 0.25, 0.05]])
    out = F.translate_window(td, delta)
    for key in (keys.WRIST, keys.HIST_WRIST, keys.ACTION_CHUNK):  # [0:3] and [10:13] of the 20-D layout
        diff = out[key] - td[key]
        d = delta.reshape(4, *([1] * (diff.ndim - 2)), 3)
        torch.testing.assert_close(diff[..., 0:3], d.expand_as(diff[..., 0:3]))
        torch.testing.assert_close(diff[..., 10:13], d.expand_as(diff[..., 10:13]))
        rest = torch.ones(20, dtype=torch.bool)
        rest[0:3] = rest[10:13] = False
        assert torch.equal(out[key][..., rest], td[key][..., rest]), key  # rotations, closures
    for key, mask_key in ((keys.TOKENS, keys.TOKEN_MASK), (keys.HIST_TOKENS, keys.HIST_TOKEN_MASK),
                          (keys.FUTURE_TOKENS, keys.TOKEN_MASK)):
        diff = out[key] - td[key]
        mask = td[mask_key]
        d = delta.reshape(4, *([1] * (diff.ndim - 2)), 3).expand_as(diff[..., :3])
        torch.testing.assert_close(diff[..., :3][mask], d[mask])  # real tokens move
        assert (diff[..., :3][~mask] == 0).all() and (diff[..., 3:] == 0).all(), key  # padding, the rest stay
    for key in (keys.POINTS, keys.FUTURE_POINTS):
        torch.testing.assert_close(out[key] - td[key], delta[:, None, None].expand_as(td[key]))
    for key in td.keys(include_nested=True, leaves_only=True):
        if key not in F.HAND_KEYS + F.POINT_KEYS + tuple(k for k, _ in F.TOKEN_KEYS):
            assert torch.equal(out[key], td[key]), key  # masks, visibilities, ids, ... untouched
    assert not torch.equal(out[keys.WRIST], td[keys.WRIST]) and td is not out  # the input is not modified
    with pytest.raises(ValueError, match="delta"):
        F.translate_window(td, delta[:2])


def test_reference_frame_removes_the_layout_offset(models, data):
    """A reference identical to the failed state but shifted on the table (every position moved by the same
    offset): with reference_frame="failed" its candidates equal those of the unshifted reference."""
    fail = data[1][:4].clone()
    offset = torch.tensor([[0.3, -0.2, 0.0], [-0.4, 0.1, 0.05], [0.2, 0.2, 0.0], [0.0, -0.5, 0.1]])
    shifted = F.translate_window(fail, offset)
    ref = torch.arange(4)

    def chunks(bank, frame):
        dgac = make(models, bank, reference_frame=frame, **OPEN)
        dgac.manual_seed(7)
        return dgac.candidates(fail, ref)

    same, moved = chunks(fail, "failed"), chunks(shifted, "failed")
    torch.testing.assert_close(moved[0], same[0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(moved[1], same[1], atol=1e-4, rtol=1e-4)
    by_object = chunks(shifted, "object")  # a rigid shift moves the objects as much as the hand
    torch.testing.assert_close(by_object[0], same[0], atol=1e-4, rtol=1e-4)
    absolute = chunks(shifted, "absolute")
    torch.testing.assert_close(chunks(fail, "absolute")[0], same[0], atol=1e-4, rtol=1e-4)  # Δ = 0: no change
    assert (absolute[0] - same[0]).abs().max() > 1e-2  # the absolute reference pulls toward the other layout


def test_object_frame_keeps_the_reference_hand_relative_to_the_object(data):
    """``reference_frame="object"``: the reference is moved so the object nearest the failed hand coincides; its
    hand keeps its pose relative to that object (where the successful trajectory held it)."""
    from dgacrl.world_state import object_token_mask

    fail = data[1][:3].clone()
    hand_shift = torch.tensor([[0.03, 0.0, 0.0], [0.0, -0.04, 0.02], [0.01, 0.01, 0.0]])
    ref = fail.clone()  # the same scene with the hand displaced relative to every object
    for key in (keys.WRIST, keys.HIST_WRIST, keys.ACTION_CHUNK):
        x = ref[key].clone()
        x[..., 0:3] += hand_shift.reshape(3, *([1] * (x.ndim - 2)), 3)
        ref.set(key, x)
    torch.testing.assert_close(F.object_delta(fail, ref), torch.zeros(3, 3))  # objects already coincide
    torch.testing.assert_close(F.frame_delta("failed", fail, ref), -hand_shift)
    layout = torch.tensor([[0.2, 0.1, 0.0], [-0.1, 0.3, 0.0], [0.0, 0.0, 0.05]])
    moved = F.translate_window(ref, layout)  # and on another spot of the table
    torch.testing.assert_close(F.object_delta(fail, moved), -layout)
    # k is the real object nearest the failed hand
    obj = object_token_mask(fail[keys.TOKENS], fail[keys.TOKEN_MASK])
    pos = fail[keys.TOKENS][..., :3]
    reach = (pos - fail[keys.WRIST][:, None, :3]).norm(dim=-1).masked_fill(~obj, float("inf"))
    k = reach.argmin(1)
    other = fail.clone()
    tokens = other[keys.TOKENS].clone()
    far = obj.clone()
    far[torch.arange(3), k] = False
    tokens[..., :3] += 0.5 * far[..., None]  # move every object but k: the delta does not change
    other.set(keys.TOKENS, tokens)
    torch.testing.assert_close(F.object_delta(fail, other), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="no translation"):
        F.frame_delta("absolute", fail, ref)


def test_predicted_wrist_pose_from_the_command_keeps_f_closure():
    """``wrist_pose="command"``: the hands' poses of a_{t+H-2}, the closures decoded from f's effector token."""
    from dgacrl.dgac.candidates import predicted_wrist
    from dgacrl.geometry import CLOSURE, HAND_DIM
    from dgacrl.world_state import effector_tokens

    wrist = np.zeros(20, np.float32)
    wrist[3], wrist[7], wrist[CLOSURE] = 1.0, 1.0, 0.4  # identity rotation (6D), closure 0.4
    wrist[HAND_DIM:] = wrist[:HAND_DIM]
    objects = np.zeros((2, 45), np.float32)
    z = torch.as_tensor(np.concatenate([objects, effector_tokens(wrist, 1)]))[None, None]  # [1, 1, 3, 45]
    td = TensorDict({keys.TOKENS: z[:, 0]}, batch_size=[1])
    chunks = torch.zeros(1, 1, 4, 20)
    chunks[..., 0] = torch.arange(4.0)  # x of hand 0 per chunk step
    chunks[..., CLOSURE] = 1.0
    eff = predicted_wrist(td, z, chunks)
    cmd = predicted_wrist(td, z, chunks, "command")
    assert float(eff[0, 0, CLOSURE]) == pytest.approx(0.4) and float(eff[0, 0, 0]) == 0.0
    assert float(cmd[0, 0, 0]) == 2.0 and float(cmd[0, 0, CLOSURE]) == pytest.approx(0.4)
    with pytest.raises(ValueError, match="wrist_pose"):
        predicted_wrist(td, z, chunks, "teleport")
