"""DGAC on a TorchRL user's buffer: FrameWindows cuts the windows of data/windows.py from collector frames, so
Compose(FrameWindows, DGACTransform) relabels failed states sampled from a plain replay buffer filled by a
Collector (docs/dgac.md); DGACTransform.clone() owns its generator and counters, forward leaves its input."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import Compose

from dgacrl import keys
from dgacrl.data.episode import episode_from_frames, make_meta
from dgacrl.data.windows import EpisodeWindows, WindowConfig
from dgacrl.dgac import DGACConfig, DGACTransform
from dgacrl.dgac.frame_windows import WINDOW_KEYS, FrameWindows
from dgacrl.envs import make_torchrl_env
from dgacrl.models import DataShapes
from tests.model_helpers import tiny_models

HISTORY, CHUNK, STEPS = 4, 5, 9
OPEN = dict(delta_v=float("inf"), delta_s=0.0)


class Drift(torch.nn.Module):
    """Commands the current wrist pose moved 1 cm along x: a valid 20-D policy whose actions change."""

    def forward(self, wrist):
        a = wrist.clone()
        a[..., 0] += 0.01
        return a


def make_env():
    return make_torchrl_env("box", "hand", seeds=range(100, 200), obs={"history": HISTORY},
                            task_kwargs={"max_steps": STEPS})


@pytest.fixture(scope="module")
def buffer():
    """A plain TorchRL buffer of 3 collector batches (4 episodes of 9 steps, then 6 steps of a 5th), as a user
    fills it."""
    policy = TensorDictModule(Drift(), in_keys=[keys.WRIST], out_keys=[keys.ACTION])
    collector = Collector(make_env, policy, frames_per_batch=14, total_frames=42)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    for batch in collector:
        rb.extend(batch)
    collector.shutdown()
    return rb


def test_windows_of_collector_frames_are_the_episode_windows(buffer):
    frames = buffer[:]
    win = FrameWindows(HISTORY, CHUNK, instruction_id=0)(frames)
    # the reference: the same episodes in the on-disk format, cut by EpisodeWindows
    done = frames[keys.NEXT, keys.DONE].reshape(-1).nonzero().reshape(-1).tolist()
    episodes, start = [], 0
    for end in done:
        steps = frames[start:end + 1]
        obs = steps.select(*keys.OBSERVATION_KEYS)
        ep = torch.cat([obs, steps[-1:].get(keys.NEXT).select(*keys.OBSERVATION_KEYS)])
        ep[keys.ACTION] = torch.cat([steps[keys.ACTION], steps[keys.ACTION][-1:]])
        ep[keys.REWARD] = torch.cat([torch.zeros(1), steps[keys.NEXT, keys.REWARD].reshape(-1)])
        episodes.append((episode_from_frames(ep, torch.eye(4).numpy()), make_meta(
            len(ep), False, "x", "box", "hand", 0.1, torch.eye(3).numpy())))
        start = end + 1
    assert len(episodes) == 4 and start == 36  # 4 whole episodes, then 6 steps of one still running
    ref = EpisodeWindows(episodes, WindowConfig(history=HISTORY, chunk=CHUNK, indicator=1))
    not_last = torch.cat([ref.episode_indices(e)[:-1] for e in range(ref.num_episodes)])  # root frames only
    want = ref.__getitems__(not_last)
    # the whole episodes' frames all make windows; of the running one, those whose chunk is collected
    assert win.batch_size[0] == 36 + (6 - CHUNK + 1)
    got = win[:36]
    for k in WINDOW_KEYS:
        assert torch.equal(got[k], want[k].to(got[k].dtype)), k


def test_compose_with_dgac_on_a_sliced_replay_buffer(buffer):
    frames = buffer[:]
    Lz, D = frames[keys.TOKENS].shape[1:]
    Lp = frames[keys.POINTS].shape[1]
    models, _ = tiny_models(DataShapes(token_dim=D, max_tokens=Lz, n_points=Lp, history=HISTORY, chunk=CHUNK,
                                       vocab_size=4))
    windows = FrameWindows(HISTORY, CHUNK, instruction_id=0)
    dgac = DGACTransform(models["policy"], models["dynamics"], models["value"],
                         DGACConfig(n_candidates=3, batch_size=4, **OPEN)).set_reference(windows(frames))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))  # as docs/dgac.md: a plain buffer of frames
    rb.extend(frames)
    rb.set_sampler(SliceSampler(slice_len=HISTORY + CHUNK - 1, end_key=(keys.NEXT, keys.DONE), strict_length=False))
    rb.append_transform(Compose(windows, dgac))
    out = rb.sample(2 * (HISTORY + CHUNK - 1))
    assert out.batch_size[0] >= 1 and out[keys.REPAIRED].all()
    assert out[keys.ACTION_CHUNK].shape[1:] == (CHUNK, 20)
    assert not torch.equal(out[keys.ACTION_CHUNK], out[keys.ORIGINAL_ACTION])
    assert keys.REPAIRED not in rb.storage[:].keys()  # sampling leaves the stored frames as they were


def test_dgac_clone_owns_its_generator_and_forward_leaves_its_input(buffer):
    frames = buffer[:]
    Lz, D = frames[keys.TOKENS].shape[1:]
    models, _ = tiny_models(DataShapes(token_dim=D, max_tokens=Lz, n_points=frames[keys.POINTS].shape[1],
                                       history=HISTORY, chunk=CHUNK, vocab_size=4))
    win = FrameWindows(HISTORY, CHUNK, instruction_id=0)(frames)
    dgac = DGACTransform(models["policy"], models["dynamics"], models["value"],
                         DGACConfig(n_candidates=3, **OPEN)).set_reference(win)
    copy = dgac.clone()
    before = win.clone()
    a = dgac(win[:6])
    assert set(win.keys()) == set(before.keys()) and torch.equal(win[keys.ACTION_CHUNK], before[keys.ACTION_CHUNK])
    assert copy.stats()["failed_states"] == 0 and dgac.stats()["failed_states"] == 6
    b = copy(win[:6])  # the copy starts where the original was when cloned: the same candidates
    torch.testing.assert_close(a[keys.ACTION_CHUNK], b[keys.ACTION_CHUNK])


def test_frames_without_the_collector_keys_say_what_to_add():
    from tensordict import TensorDict

    with pytest.raises(KeyError, match="InitTracker"):
        FrameWindows(HISTORY, CHUNK)(TensorDict({keys.TOKENS: torch.zeros(3, 2, 2)}, batch_size=[3]))
    with pytest.raises(ValueError, match="both must be >= 1"):
        FrameWindows(0, CHUNK)
