"""The deployed flow policy as a TensorDict module: observation keys in, the executed action out.

``make_policy_module`` = ``TensorDictSequential(ObservationHistory, MultiStepActorWrapper(ChunkSampler))``:

- ``ObservationHistory`` keeps the last H' frames (``hist_tokens [*B, H', Lz, D]``, ``hist_token_mask
  [*B, H', Lz]``, ``hist_wrist [*B, H', 20]``) and the step ``policy_step`` in the tensordict the env carries
  from step to step; on ``is_init`` (TorchRL's ``InitTracker``) it restarts from the frame repeated H' times
  (the static past of the training windows, ``data/windows.py``);
- ``ChunkSampler`` samples ``action_chunk [*B, H, 20]`` from the flow policy with the module's indicator I
  and classifier-free guidance weight (paper, CFGRL); the noise of the k-th chunk of an episode is the k-th
  draw ``randn(1, H, 20)`` of a generator seeded with the episode's ``episode_seed``, so an episode depends on
  its seed only (not on the worker, the batch or the episodes before it);
- TorchRL's ``MultiStepActorWrapper`` plays the chunk receding-horizon: re-plans every ``execute`` steps.

Works with ``env.rollout(max_steps, policy)`` and TorchRL collectors on ``envs.make_torchrl_env`` envs (they
write ``is_init`` and ``episode_seed``); ``check_policy_env`` says what an env lacks.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.modules import MultiStepActorWrapper

from dgacrl import keys
from dgacrl.data.windows import WindowConfig
from dgacrl.geometry import ACTION_DIM

#: (observation key, history key) pairs ObservationHistory stacks
HISTORY_KEYS = ((keys.TOKENS, keys.HIST_TOKENS), (keys.TOKEN_MASK, keys.HIST_TOKEN_MASK),
                (keys.WRIST, keys.HIST_WRIST))


def _init_mask(td: TensorDictBase) -> torch.Tensor:
    """``is_init [*B, 1]`` (or ``[*B]``) -> bool ``[*B]``."""
    init = td.get(keys.IS_INIT, None)
    if init is None:
        raise KeyError(f"the policy needs {keys.IS_INIT!r} on every step: add TorchRL's InitTracker("
                       f"init_key={keys.IS_INIT!r}) to the env (envs.make_torchrl_env does).")
    return init.reshape(td.batch_size).to(torch.bool)


class ObservationHistory(TensorDictModuleBase):
    """Appends the current frame to the H'-frame history carried in the tensordict (see module docstring);
    ``policy_step [*B]`` counts the steps since ``is_init``."""

    def __init__(self, history: int):
        super().__init__()
        if history < 1:
            raise ValueError(f"history H' must be >= 1, got {history}.")
        self.history = int(history)
        self.in_keys = [k for k, _ in HISTORY_KEYS] + [keys.IS_INIT]
        self.out_keys = [h for _, h in HISTORY_KEYS] + [keys.POLICY_STEP]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        init = _init_mask(td)
        d = td.batch_dims  # the history axis goes right after the batch
        step = td.get(keys.POLICY_STEP, None)
        for key, hkey in HISTORY_KEYS:
            cur = td.get(key).unsqueeze(d)
            fresh = cur.expand(*cur.shape[:d], self.history, *cur.shape[d + 1:])
            prev = td.get(hkey, None)
            if prev is None or step is None:
                if not bool(init.all()):
                    raise RuntimeError(f"{hkey!r} is missing on a step that is not an episode's first: the env "
                                       "must carry the policy's outputs from step to step (TorchRL's rollout "
                                       "and collectors do).")
                hist = fresh.clone()
            else:
                rolled = torch.cat([prev.narrow(d, 1, self.history - 1), cur], dim=d)
                hist = torch.where(init.reshape(*init.shape, *([1] * (rolled.ndim - d))), fresh, rolled)
            td.set(hkey, hist)
        step = torch.zeros(td.batch_size, dtype=torch.long) if step is None else step + 1
        td.set(keys.POLICY_STEP, torch.where(init, torch.zeros_like(step), step))
        return td


class ChunkNoise:
    """The initial noise ``[1, H, 20]`` of chunk ``k`` of the episode with seed ``s``: the k-th draw of
    ``torch.Generator().manual_seed(s)`` (a cache keeps each seed's generator at its next draw)."""

    def __init__(self, chunk: int):
        self.shape = (1, chunk, ACTION_DIM)
        self._cache: dict[int, tuple[torch.Generator, int]] = {}

    def __call__(self, seed: int, k: int) -> torch.Tensor:
        g, drawn = self._cache.get(seed, (None, None))
        if g is None or drawn > k:
            g, drawn = torch.Generator().manual_seed(seed), 0
        while drawn < k:  # skip the draws of the chunks before k
            torch.randn(self.shape, generator=g)
            drawn += 1
        noise = torch.randn(self.shape, generator=g)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[seed] = (g, k + 1)
        return noise

    def __getstate__(self):  # generators do not pickle: a copy starts with an empty cache
        return {"shape": self.shape, "_cache": {}}


class ChunkSampler(TensorDictModuleBase):
    """``hist_* [N, H', ...], episode_seed [N], policy_step [N] -> action_chunk [N, H, 20]``: one flow-policy
    sample per row, conditioned on ``instruction_id`` and the indicator I, classifier-free guided with weight
    ``guidance`` towards I (``guidance`` 1: the conditional policy), ``steps`` Euler steps (None: the policy's)."""

    def __init__(self, policy: torch.nn.Module, instruction_id: int, indicator: int, execute: int,
                 guidance: float = 1.0, steps: int | None = None):
        super().__init__()
        self.policy, self.guidance, self.steps, self.execute = policy, float(guidance), steps, int(execute)
        self.instruction_id, self.indicator = int(instruction_id), int(indicator)
        self.noise = ChunkNoise(policy.horizon)
        self.in_keys = [h for _, h in HISTORY_KEYS] + [keys.EPISODE_SEED, keys.POLICY_STEP]
        self.out_keys = [keys.ACTION_CHUNK]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        flat = td.reshape(-1)
        n = flat.numel()
        if keys.EPISODE_SEED not in flat.keys():
            raise KeyError(f"the policy draws each episode's noise from its {keys.EPISODE_SEED!r}: build the env with "
                           "envs.make_torchrl_env (EpisodeSeeds writes it), or add that entry.")
        ctx_in = TensorDict({h: flat.get(h) for _, h in HISTORY_KEYS}, batch_size=[n])
        ctx_in[keys.INSTRUCTION_ID] = torch.full((n,), self.instruction_id, dtype=torch.long)
        ctx_in[keys.INDICATOR] = torch.full((n,), self.indicator, dtype=torch.long)
        seed_t = flat.get(keys.EPISODE_SEED).reshape(n)
        real = (seed_t >= 0).nonzero().reshape(-1)  # a spare episode (seed < 0, never kept) holds the wrist
        chunk = flat.get(keys.HIST_WRIST)[:, -1:].expand(n, self.policy.horizon, ACTION_DIM).clone()
        if len(real):
            ks = (flat.get(keys.POLICY_STEP).reshape(n) // self.execute)[real].tolist()
            noise = torch.cat([self.noise(int(s), int(k)) for s, k in zip(seed_t[real].tolist(), ks)])
            sub = ctx_in[real]
            ctx = self.policy.encode(sub)
            ctx_uncond = self.policy.encode(sub, indicator=2) if self.guidance != 1.0 else None
            chunk[real] = self.policy.sample(ctx, noise=noise, steps=self.steps, guidance=self.guidance,
                                             ctx_uncond=ctx_uncond).to(chunk.dtype)
        td.set(keys.ACTION_CHUNK, chunk.reshape(*td.batch_size, *chunk.shape[1:]))
        return td


def make_policy_module(policy: torch.nn.Module, window: WindowConfig, instruction_id: int,
                       execute: int | None = None, indicator: int | None = None, guidance: float = 1.0,
                       steps: int | None = None) -> TensorDictSequential:
    """The deployed policy: reads ``tokens``, ``token_mask``, ``wrist_state``, ``is_init``, ``episode_seed``,
    writes ``action [*B, 20]`` (and carries ``hist_*``, ``policy_step``, ``action_chunk``, ``counter``).
    Samples a chunk ``a_{t:t+H-1}`` every ``execute`` steps (default H // 2) and plays its first ``execute``
    actions; ``indicator`` (default ``window.indicator``) and ``guidance`` as in ``ChunkSampler``."""
    H = window.chunk
    execute = execute or max(1, H // 2)
    if not 1 <= execute <= H:
        raise ValueError(f"execute must be in [1, H={H}], got {execute}.")
    if policy.horizon != H:
        raise ValueError(f"the policy samples chunks of H={policy.horizon}, the window says H={H}: use the bundle's "
                         "window (info['window']).")
    policy.eval()
    sampler = ChunkSampler(policy, instruction_id, window.indicator if indicator is None else indicator, execute,
                           guidance, steps)
    actor = MultiStepActorWrapper(sampler, n_steps=H, replan_interval=execute, chunk_keys=[keys.ACTION_CHUNK],
                                  action_keys=[keys.ACTION], init_key=keys.IS_INIT)
    return DeployedPolicy(TensorDictSequential(ObservationHistory(window.history), actor))


class DeployedPolicy(TensorDictModuleBase):
    """``make_policy_module``'s result: the history + chunk pipeline ``seq`` on tensordicts of any batch, an
    unbatched env's ``[]`` included (run as ``[1]``: ``MultiStepActorWrapper`` indexes the batch)."""

    def __init__(self, seq: TensorDictSequential):
        super().__init__()
        self.seq = seq
        self.in_keys, self.out_keys = list(seq.in_keys), list(seq.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims:
            return self.seq(td)
        out = self.seq(td.select(*self.in_keys, *self.out_keys, strict=False).unsqueeze(0))
        td.update(out.squeeze(0), keys_to_update=self.out_keys)
        return td


def check_policy_env(policy: TensorDictModuleBase, env) -> None:
    """Raise ``ValueError`` naming what to set when ``env`` (a TorchRL env) does not give the deployed policy
    what it reads, or the shapes differ from the model's."""
    spec = env.observation_spec
    have = set(spec.keys(True, True))
    carried = {keys.POLICY_STEP, keys.ACTION_CHUNK, "counter", *(h for _, h in HISTORY_KEYS)}
    missing = [k for k in policy.in_keys if k not in have and k not in carried]
    if missing:
        hints = {keys.IS_INIT: f"add InitTracker(init_key={keys.IS_INIT!r})",
                 keys.EPISODE_SEED: "reset episodes through envs.torchrl_env.EpisodeSeeds"}
        raise ValueError(f"the policy reads {missing}, which the env does not write; "
                         + "; ".join(hints.get(k, f"add an observation {k!r}") for k in missing)
                         + " (envs.make_torchrl_env builds an env with all of them).")
    sampler = next(m for m in policy.modules() if isinstance(m, ChunkSampler))
    shapes = sampler.policy.cfg.shapes
    hist = next(m for m in policy.modules() if isinstance(m, ObservationHistory)).history
    want = {keys.TOKENS: (shapes.max_tokens, shapes.token_dim), keys.WRIST: (ACTION_DIM,)}
    for key, shape in want.items():
        got = tuple(spec[key].shape[len(env.batch_size):])
        if got != shape:
            raise ValueError(f"the env's {key!r} is {got}, the policy reads {shape}: build the env with the "
                             f"bundle's observation settings (obs={{'history': {hist}, 'n_points': {shapes.n_points}}}).")
    if keys.POINTS in have:
        got = tuple(spec[keys.POINTS].shape[len(env.batch_size):])
        if got[-2] != hist:
            raise ValueError(f"the env's point history H'={got[-2]} differs from the policy's H'={hist}: build the "
                             f"env with obs={{'history': {hist}}}.")


class StepActorModule(TensorDictModuleBase):
    """A step-by-step actor (``act(obs dict) -> [20]``, e.g. a scripted expert's ``act``; ``reset()`` called on
    ``is_init`` if given) as a TensorDict module for an unbatched env: ``action [20]`` from the observation keys
    (as numpy arrays, what the gymnasium env returns). Its state lives in the actor, so it runs in this process
    (``collect_episodes(..., workers=1)``), where it carries on from episode to episode as the actor would; a
    spare episode (``episode_seed`` < 0, run after the seeds ran out and never kept) holds the wrist still
    without calling the actor, so the next collection goes on from the actor's state after the last seed."""

    def __init__(self, act: Callable[[dict], np.ndarray], reset: Callable[[], None] | None = None):
        super().__init__()
        self.act, self.reset = act, reset
        self.in_keys = [*keys.OBSERVATION_KEYS, keys.IS_INIT]
        self.out_keys = [keys.ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims:
            raise ValueError(f"StepActorModule drives one unbatched env, got a batch {tuple(td.batch_size)}.")
        spare = keys.EPISODE_SEED in td.keys() and int(td.get(keys.EPISODE_SEED)) < 0
        if spare:
            td.set(keys.ACTION, td.get(keys.WRIST).to(torch.float32).clone())
            return td
        if self.reset is not None and bool(_init_mask(td)):
            self.reset()
        obs = {k: td.get(k).numpy() for k in (*keys.OBSERVATION_KEYS, *keys.PIXEL_KEYS) if k in td.keys()}
        td.set(keys.ACTION, torch.as_tensor(np.asarray(self.act(obs), dtype=np.float32)))
        return td
