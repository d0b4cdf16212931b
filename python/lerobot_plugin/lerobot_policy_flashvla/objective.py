"""FlashVLA's multi-buffer joint objective and its streaming decoder, written once for every family.

A family module (`smolvla_flashvla`, `pi05_flashvla`) supplies how its LeRobot policy embeds the
prefix (`prefix`), embeds a buffer at per-token times (`embed`), runs the expert over
[prefix ; suffix] under a boolean mask (`expert`) and one streaming tick (`tick_velocity`); this
module packs the N cold-start configurations (`packing.py`), draws the times and noise, and
computes the loss and the stream from them.
"""

import numpy as np
import torch
import torch.nn.functional as F

from . import packing


class BatchDraws:
    """Times from one numpy Generator and noise from one torch Generator, drawn per batch: how
    `train/` trained the shipped Meta-World checkpoints. Correct on one process only (another
    process would draw the same numbers for different samples)."""

    def __init__(self, rng, generator):
        self.rng, self.generator = rng, generator

    def draw(self, index, n, c, a):
        b = len(index)
        times = packing.sample_times(self.rng, b, n)
        noise = torch.randn((b, n * n * c, a), generator=self.generator)
        return times, noise


class KeyedDraws:
    """Each sample's times and noise from its own key (seed, draw count, the sample's dataset
    index): the draws do not depend on which process holds the sample nor on the batch around it,
    so a run on K processes draws what one process with the same global batch draws. `count` is
    the number of training forwards so far; the trainer saves it with its checkpoint."""

    def __init__(self, seed, count=0):
        self.seed, self.count = seed, count

    def draw(self, index, n, c, a):
        times, noise = [], []
        for i in index:
            rng = np.random.default_rng([self.seed, self.count, int(i)])
            u = rng.beta(packing.BETA_ALPHA, packing.BETA_BETA, size=(1, n, n))
            times.append(packing.per_chunk_times(u, n)[0])
            gen = torch.Generator().manual_seed(int(rng.integers(2**63 - 1)))
            noise.append(torch.randn((n * n * c, a), generator=gen))
        return np.stack(times), torch.stack(noise)


def _world_total(x):
    """`x` summed over the processes of a torch.distributed run (itself on one process), and the
    number of processes: a loss normalised by the global count, times the world size, averages
    (as DDP averages gradients) to the one-process loss over the global batch."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        total = x.detach().clone()
        dist.all_reduce(total)
        return total, dist.get_world_size()
    return x.detach(), 1


def flashvla_loss(family, policy, batch, n, c, draws, chunk_causal=True, reduction="mean"):
    """The multi-buffer joint flow-matching loss on a preprocessed batch whose `action` holds the
    N·C future actions: all N cold-start configurations packed into each sample, isolated from
    each other; per-chunk Beta times; MSE(ε − a, v) averaged over real, in-episode tokens of the
    whole (global) batch. `reduction="none"` gives each sample's mean instead."""
    prefix_embs, prefix_pad, prefix_marks = family.prefix(policy, batch)
    actions = policy.prepare_action(batch)
    b, _, a = actions.shape
    is_pad = batch["action_is_pad"].cpu().numpy()
    targets, loss_mask = packing.packed_targets(actions.detach().cpu().numpy(), is_pad, n, c)
    index = batch["index"].reshape(-1).tolist() if "index" in batch else list(range(b))
    times, noise = draws.draw(index, n, c, a)
    t_tok = packing.token_times(times, c)
    _, _, real = packing.suffix_layout(n, c)
    mask = packing.packed_attention_mask(prefix_pad.cpu().numpy(), prefix_marks.cpu().numpy(), n, c, chunk_causal)
    pos = packing.packed_positions(prefix_pad.cpu().numpy(), n, c)

    dev = actions.device
    target = torch.from_numpy(targets).to(dev)
    t = torch.from_numpy(t_tok).to(dev, torch.float32)
    noise = noise.to(dev)
    x_t = t[..., None] * noise + (1 - t[..., None]) * target
    keep = torch.from_numpy(np.broadcast_to(real, (b, len(real))).copy()).to(dev, torch.float32)[..., None]
    suffix, cond = family.embed(policy, x_t, t, keep)
    v = family.expert(policy, prefix_embs, suffix, cond, torch.from_numpy(mask).to(dev),
                      torch.from_numpy(pos).to(dev))
    lm = torch.from_numpy(loss_mask).to(dev, torch.float32)[..., None]
    dims = policy.config.action_feature.shape[0]
    err = F.mse_loss(noise - target, v, reduction="none")[..., :dims] * lm
    if reduction == "none":
        return err.sum(dim=(1, 2)) / (lm.sum(dim=(1, 2)) * dims).clamp_min(1)
    count, world = _world_total(lm.sum() * dims)
    return err.sum() * world / count.clamp_min(1)


@torch.no_grad()
def packed_velocity(family, policy, batch, n, c, x, chunk_causal=True):
    """The packed training forward at inference times: config k holds `x[k]` ([N·C, A], its pads
    zero) at the times of cold-start call k (k+1 real slots; the steady state for k = N-1).
    Returns the velocity [N, N·C, A] per config. Batch of one."""
    prefix_embs, prefix_pad, prefix_marks = family.prefix(policy, batch)
    _, _, real = packing.suffix_layout(n, c)
    t_slot = np.stack([packing.inference_times(n, k + 1) for k in range(n)])[None]
    t = torch.from_numpy(packing.token_times(t_slot, c)).to(torch.float32)
    keep = torch.from_numpy(real.copy()).to(torch.float32)[None, :, None]
    suffix, cond = family.embed(policy, x.reshape(1, n * n * c, -1), t, keep)
    mask = packing.packed_attention_mask(prefix_pad.numpy(), prefix_marks.numpy(), n, c, chunk_causal)
    pos = packing.packed_positions(prefix_pad.numpy(), n, c)
    v = family.expert(policy, prefix_embs, suffix, cond, torch.from_numpy(mask), torch.from_numpy(pos))
    return v.reshape(n, n * c, -1)


def tick_inputs(n, c, real):
    """A tick's per-token times [1, N·C] and real-token mask [N·C] with `real` real slots."""
    t = torch.tensor(np.repeat(packing.inference_times(n, real), c), dtype=torch.float32)[None]
    return t, torch.arange(n * c) // c < real


class TorchStream:
    """FlashVLA's streaming decoder in PyTorch, tick for tick what flashvla runs: N slots of C
    actions at the inference times, one expert pass per tick, an Euler step of 1/N for every
    slot, the cleanest slot popped once the buffer is full (N - 1 cold-start ticks first). Chunks
    come back normalised, as LeRobot's policies return them (its postprocessor un-normalises);
    during the cold start `step` returns None (the caller holds)."""

    def __init__(self, family, policy, n, c, chunk_causal, seed=0):
        self.family, self.policy, self.n, self.c, self.causal = family, policy, n, c, chunk_causal
        self.a = policy.config.max_action_dim
        self.generator = torch.Generator().manual_seed(seed)
        self.reset()

    def _noise(self):
        if self.next_noise is not None:
            x, self.next_noise = self.next_noise, None
            return x
        return torch.randn((self.c, self.a), generator=self.generator)

    def reset(self, noise=None):
        """A new episode: slot 0 gets `noise` ([C, max_action_dim]) or the stream's own."""
        self.next_noise = None
        self.x = torch.zeros(self.n * self.c, self.a)
        self.x[:self.c] = noise if noise is not None else self._noise()
        self.real = 1

    def set_next_noise(self, noise):
        """The fresh slot the next tick appends, instead of the stream's own noise."""
        self.next_noise = torch.as_tensor(noise, dtype=torch.float32).reshape(self.c, self.a)

    @torch.no_grad()
    def step(self, batch):
        """One tick on a preprocessed batch of one. Returns the popped chunk [C, action_dim]
        (normalised) or None during the cold start."""
        n, c = self.n, self.c
        v = self.family.tick_velocity(self.policy, batch, n, c, self.x, self.real, self.causal)
        x = self.x - v / n
        chunk = None
        if self.real < n:
            x[(self.real + 1) * c:] = 0
            x[self.real * c:(self.real + 1) * c] = self._noise()
            self.real += 1
        else:
            dim = self.policy.config.action_feature.shape[0]
            chunk = x[:c, :dim].clone()
            nxt = torch.zeros_like(x)
            nxt[:(n - 1) * c] = x[c:]
            nxt[(n - 1) * c:] = self._noise()
            x = nxt
        self.x = x
        return chunk
