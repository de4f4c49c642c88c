"""Networks: temporal U-Net (denoiser), half U-Net (return energy), MLPs, Gaussian policy.

Shapes: trajectories are (B, H, C) with C = obs_dim + act_dim (per step [s_t, a_t]); the
convolutions run over H with C as channels. Noise levels k are FLOAT tensors of shape (B,)
(k = 0 is clean, k = T pure noise).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of a continuous noise level.

    The level is cast to float and rescaled to [0, 1000] (``scale = 1000 / T``) before the
    sin/cos features, so all ``dim/2`` frequencies vary over the schedule. (Feeding an integer
    step into a frequency table that is itself computed in integer arithmetic makes every
    frequency but the first zero: a fault of public reference code this avoids.)
    """

    def __init__(self, dim: int, scale: float = 1.0) -> None:
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"time embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.scale = float(scale)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        """(B,) noise levels -> (B, dim)."""
        arg = (k.float() * self.scale)[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype a matmul on ``x`` runs in: the autocast dtype when autocast is on, else x's."""
    dev = x.device.type
    return torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype


class _MatrixCache:
    """Mixin for the conv layers: their matmul matrices (taps permuted/concatenated, cast to the
    compute dtype) are built once and reused while the weight is frozen.

    A cached matrix is reused only while the weight's storage and in-place version are unchanged
    (optimizer steps and ``load_state_dict`` bump the version), and never when autograd must
    reach the weight (grad enabled and ``weight.requires_grad``): training is unaffected.
    """

    def _matrix(self, key: object, dtype: torch.dtype, build) -> torch.Tensor:
        w = self.weight
        if torch.compiler.is_compiling():  # inside a compiled graph weights are graph inputs: no cache
            return build(w).to(dtype)
        if torch.is_grad_enabled() and w.requires_grad:
            return build(w).to(dtype)
        cache = self.__dict__.setdefault("_mat_cache", {})
        tag = (w._version, w.data_ptr(), w.device, dtype)
        hit = cache.get(key)
        if hit is not None and hit[0] == tag:
            return hit[1]
        m = build(w.detach()).to(dtype).contiguous()
        cache[key] = (tag, m)
        return m


def _linear_blc(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """F.linear on (B, L, K) as ONE (B L, K) matmul. A 3-D input's input gradient under
    torch.compile can otherwise become a batched matmul over B copies of the weight (the
    Walker2d return energy at L = 4: a 42 MB copy per guided step, 640 x 256 x 128)."""
    b, length = x.shape[0], x.shape[1]
    return F.linear(x.reshape(b * length, x.shape[2]), w, bias).view(b, length, w.shape[0])


# rows x length x input channels from which torch's float32 CPU convolution beats the matmul form
# (benchmarks/bench_conv.py; docs/performance.md)
NATIVE_CONV_MIN_WORK = 16_384


def conv_path(x: torch.Tensor, c_in: int, kernel: int) -> str:
    """Which kernel :class:`TemporalConv` runs on ``x`` (B, L, C_in): "im2col" or "conv1d".

    torch's convolution where it is the faster kernel: on CPU in float32, when no tap is dropped
    (L > kernel // 2) and the input is large enough. bfloat16 on CPU (the matmul form is as fast or
    faster there: oneDNN's bfloat16 convolution is not), float64 and GPUs (not benchmarked) keep the
    matmul form, as does every 1x1 convolution (a plain matmul).
    """
    b, length = x.shape[0], x.shape[1]
    if (x.device.type == "cpu" and _compute_dtype(x) == torch.float32 and kernel > 1
            and length > kernel // 2 and b * length * c_in >= NATIVE_CONV_MIN_WORK):
        return "conv1d"
    return "im2col"


class TemporalConv(_MatrixCache, nn.Conv1d):
    """'Same'-padded, stride-1 Conv1d on (B, L, C) tensors.

    Two kernels give the same convolution (to rounding); :func:`conv_path` picks one from the
    device, the compute dtype and the shape, never from timings, so a run's numerics do not
    depend on the machine's load:

    - ``im2col``: one matmul over the taps. Taps that can only ever see zero padding (kernel wider
      than 2L - 1) are dropped, which is exact and saves most of the work at the deep, short levels
      (H = 4 -> L = 2, 1). Under autocast the input is cast BEFORE the im2col copies (half the
      bytes); the numerics are those of autocast's own cast.
    - ``conv1d``: torch's convolution on the transposed view, faster where L is long.

    The weight keeps the nn.Conv1d layout (C_out, C_in, K).
    """

    def __init__(self, c_in: int, c_out: int, kernel: int) -> None:
        if kernel % 2 == 0:
            raise ValueError(f"kernel size must be odd, got {kernel}")
        super().__init__(c_in, c_out, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, C_in) -> (B, L, C_out)."""
        if conv_path(x, self.in_channels, self.kernel_size[0]) == "conv1d":
            return self.native(x)
        return self.im2col(x)

    def im2col(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[1]
        c = self.kernel_size[0] // 2
        r = min(c, length - 1)
        dt = _compute_dtype(x)
        x = x.to(dt)
        w = self._matrix(r, dt, lambda w: w[:, :, c - r : c + r + 1].permute(0, 2, 1).reshape(w.shape[0], -1))
        if r == 0:
            return _linear_blc(x, w, self.bias)
        xp = F.pad(x, (0, 0, r, r))
        cols = torch.cat([xp[:, j : j + length] for j in range(2 * r + 1)], dim=-1)
        return _linear_blc(cols, w, self.bias)

    def native(self, x: torch.Tensor) -> torch.Tensor:
        # the (B, L, C) layout the U-Net's norms and matmuls read: the copy back is part of the cost
        return F.conv1d(x.transpose(1, 2), self.weight, self.bias, padding=self.padding).transpose(1, 2).contiguous()


class TemporalDown(_MatrixCache, nn.Conv1d):
    """Conv1d(C, C, 3, stride=2, padding=1) on (B, L, C): L -> ceil(L / 2)."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        l_out = (x.shape[1] - 1) // 2 + 1
        dt = _compute_dtype(x)
        xp = F.pad(x.to(dt), (0, 0, 1, 1))
        cols = torch.cat([xp[:, j : j + 2 * (l_out - 1) + 1 : 2] for j in range(3)], dim=-1)
        w = self._matrix("down", dt, lambda w: w.permute(0, 2, 1).reshape(w.shape[0], -1))
        return _linear_blc(cols, w, self.bias)


class TemporalUp(_MatrixCache, nn.ConvTranspose1d):
    """ConvTranspose1d(C, C, 4, stride=2, padding=1) on (B, L, C): L -> 2L, as two matmuls.

    out[2m] = W1' x[m] + W3' x[m-1] and out[2m+1] = W2' x[m] + W0' x[m+1] (W_j' = weight[:, :, j]^T).
    """

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, 4, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, c = x.shape
        dt = _compute_dtype(x)
        xp = F.pad(x.to(dt), (0, 0, 1, 1))
        prev, cur, nxt = xp[:, :length], xp[:, 1 : length + 1], xp[:, 2:]
        w_even = self._matrix("even", dt, lambda w: torch.cat([w[:, :, 1].T, w[:, :, 3].T], 1))
        w_odd = self._matrix("odd", dt, lambda w: torch.cat([w[:, :, 2].T, w[:, :, 0].T], 1))
        even = _linear_blc(torch.cat([cur, prev], -1), w_even, self.bias)
        odd = _linear_blc(torch.cat([cur, nxt], -1), w_odd, self.bias)
        return torch.stack([even, odd], dim=2).reshape(b, 2 * length, self.out_channels)


def _group_mean(t: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean of (B, L, C) float32/64 over each group's (L, C / groups) entries -> (B, 1, G, 1).

    Summed over L first (a contiguous reduction, vectorized across C), then over each group's
    channels: faster than a matmul with a 0/1 group indicator, whose 8-column output wastes the
    matmul kernel.
    """
    b, length, c = t.shape
    cg = c // groups
    return t.sum(1).view(b, groups, cg).sum(-1).div_(length * cg).view(b, 1, groups, 1)


def _mish_and_grad(y: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Mish(y) = y tanh(softplus(y)) and, if ``need_grad``, dMish/dy, with ONE exp per entry.

    With p = 1 + e^y, tanh(log p) = 1 - 2 r where r = 1 / (p^2 + 1), and d tanh(log p) / dy =
    4 p (p - 1) r^2. The exp, log1p and tanh of the direct form (and a sigmoid for the gradient)
    cost more on CPU. y is clamped at 20 inside the exp (r underflows to 0 there, so t = 1 and the
    derivative's term vanishes, as in the limit); aten::mish is a scalar loop on CPU.
    """
    p = y.clamp_max(20.0).exp_().add_(1.0)
    r = (p * p).add_(1.0).reciprocal_()
    if not need_grad:
        return r.mul_(-2.0).add_(1.0).mul_(y), None
    t = r.mul(-2.0).add_(1.0)
    out = y * t
    return out, p.sub(1.0).mul_(p).mul_(r).mul_(r).mul_(4.0).mul_(y).add_(t)


class _GroupNormMishFn(torch.autograd.Function):
    """Mish(GroupNorm(x)) on (B, L, C) in float32 (float64 if given) with a hand-written backward."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int,  # type: ignore[override]
                eps: float) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            b, length, c = x.shape
            dt = torch.float64 if x.dtype == torch.float64 else torch.float32  # float64 for gradcheck
            x, w, bb = x.to(dt), weight.to(dt), bias.to(dt)
            xv = x.view(b, length, groups, c // groups)
            d = xv - _group_mean(x, groups)
            var = _group_mean(d.square().view(b, length, c), groups)
            rstd = var.add_(eps).rsqrt_()
            need = any(ctx.needs_input_grad[:3])
            if need:
                xhat = d.mul_(rstd).view(b, length, c)
                y = torch.addcmul(bb, xhat, w)
            else:  # scale and shift in one pass: y = d * (rstd w) + b
                y = torch.addcmul(bb.view(groups, -1), d, rstd * w.view(groups, -1)).view(b, length, c)
            out, dmish = _mish_and_grad(y, need)
            if need:
                ctx.save_for_backward(xhat, rstd, dmish, w)
                ctx.groups = groups
            return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        xhat, rstd, dmish, w = ctx.saved_tensors
        g = ctx.groups
        with torch.autocast(xhat.device.type, enabled=False):
            b, length, c = xhat.shape
            gy = grad_out.to(dmish.dtype) * dmish
            gw = (gy * xhat).sum((0, 1)) if ctx.needs_input_grad[1] else None
            gb = gy.sum((0, 1)) if ctx.needs_input_grad[2] else None
            gx = None
            if ctx.needs_input_grad[0]:
                gxh = gy.mul_(w)
                m1 = _group_mean(gxh, g)
                m2 = _group_mean(gxh * xhat, g)
                # dx = rstd (gxh - mean(gxh) - xhat mean(gxh xhat)), per group
                gv = gxh.view(b, length, g, c // g)
                xv = xhat.view(b, length, g, c // g)
                gx = gv.mul_(rstd).sub_(rstd * m1).addcmul_(xv, rstd * m2, value=-1.0).view(b, length, c)
        return gx, gw, gb, None, None


def group_norm_mish(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int,
                    eps: float = 1e-5) -> torch.Tensor:
    """Mish(GroupNorm(x)) for (B, L, C) x; float32 output (statistics in float32 under autocast).

    Equals ``F.mish(F.group_norm(x.transpose(1, 2), ...).transpose(1, 2))`` to float32 rounding
    (tests/cedge_agent/models/test_cedge_models.py), forward and backward, at a fraction of the elementwise work.
    """
    if x.shape[-1] % groups:
        raise ValueError(f"channels {x.shape[-1]} not divisible by GroupNorm groups {groups}")
    return _GroupNormMishFn.apply(x, weight, bias, groups, eps)


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish as y (1 - 2 / ((1 + e^y)^2 + 1)), y clamped at 20 inside the exp so that autograd's
    backward of this composite never meets inf (used on small tensors: time MLPs, heads)."""
    e = torch.exp(torch.clamp_max(x, 20.0))
    p = e + 1.0
    return x * (1.0 - 2.0 / (p * p + 1.0))


class FastMish(nn.Module):
    """nn.Mish replacement (no parameters) using :func:`mish`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


class GroupNormBLC(nn.GroupNorm):
    """GroupNorm over (B, L, C) tensors; statistics in float32 even under bfloat16 autocast."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the native kernel on a transposed view is ~5x faster than a var_mean over strided groups
        y = F.group_norm(x.float().transpose(1, 2), self.num_groups, self.weight, self.bias, self.eps)
        return y.transpose(1, 2)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, on (B, L, C); the norm and Mish run fused (group_norm_mish)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.conv = TemporalConv(c_in, c_out, kernel)
        self.norm = GroupNormBLC(n_groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.norm
        if torch.compiler.is_compiling():
            # torch.compile fuses the plain ops itself (and differentiates them); same float32 output.
            # mish's one-exp form: inductor's vectorized tanh and log1p make F.mish 4x slower
            return mish(n(self.conv(x)))
        return group_norm_mish(self.conv(x), n.weight, n.bias, n.num_groups, n.eps)


class ResidualTemporalBlock(nn.Module):
    """Two Conv1dBlocks with the time embedding added in between, plus a residual 1x1 conv."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, n_groups)
        self.time = nn.Sequential(FastMish(), nn.Linear(emb_dim, c_out))
        self.res = TemporalConv(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """x (B, L, C_in), emb (B or 1, E) -> (B, L, C_out)."""
        h = self.block1(x) + self.time(emb)[:, None, :]
        return self.block2(h) + self.res(x)


def _time_mlp(dim: int, scale: float) -> nn.Module:
    return nn.Sequential(SinusoidalPosEmb(dim, scale), nn.Linear(dim, dim * 4), FastMish(), nn.Linear(dim * 4, dim))


def _check_groups(channels: tuple[int, ...], n_groups: int) -> None:
    for c in channels:
        if c % n_groups:
            raise ValueError(f"channel width {c} is not divisible by GroupNorm groups {n_groups}")


class TemporalUnet(nn.Module):
    """The Diffuser-style temporal U-Net denoiser D(tau_k, k) -> tau_0 estimate.

    Input (B, H, C) trajectory and (B, H, 1) known-mask channel (1 where the first state is
    inpainted), output (B, H, C). Channels per level are ``channels`` (compounded multipliers);
    each level has two residual temporal blocks and halves H (stride-2 conv) except the last.
    """

    def __init__(
        self, horizon: int, transition_dim: int, channels: tuple[int, ...], time_dim: int = 32,
        kernel: int = 5, n_groups: int = 8, n_timesteps: int = 20, cond_channel: bool = True,
    ) -> None:
        super().__init__()
        _check_groups(channels, n_groups)
        self.horizon, self.transition_dim, self.cond_channel = horizon, transition_dim, cond_channel
        c_in0 = transition_dim + (1 if cond_channel else 0)
        dims = (c_in0, *channels)
        in_out = list(zip(dims[:-1], dims[1:]))
        self.time_mlp = _time_mlp(time_dim, 1000.0 / n_timesteps)
        self.downs, self.ups = nn.ModuleList(), nn.ModuleList()
        n = len(in_out)
        for i, (ci, co) in enumerate(in_out):
            last = i == n - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(ci, co, time_dim, kernel, n_groups),
                ResidualTemporalBlock(co, co, time_dim, kernel, n_groups),
                TemporalDown(co) if not last else nn.Identity(),
            ]))
        mid = channels[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, time_dim, kernel, n_groups)
        self.mid2 = ResidualTemporalBlock(mid, mid, time_dim, kernel, n_groups)
        # As in Diffuser: each up level concatenates the skip of the same length and up-samples;
        # the full-length skip of the first level is not used.
        for ci, co in reversed(in_out[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(co * 2, ci, time_dim, kernel, n_groups),
                ResidualTemporalBlock(ci, ci, time_dim, kernel, n_groups),
                TemporalUp(ci),
            ]))
        self.final = nn.Sequential(Conv1dBlock(channels[0], channels[0], kernel, n_groups),
                                   TemporalConv(channels[0], transition_dim, 1))
        if horizon % (2 ** (n - 1)):  # skip lengths must line up after up-sampling
            raise ValueError(f"horizon {horizon} must be divisible by 2^{n - 1} for {n} U-Net levels")

    def forward(self, x: torch.Tensor, k: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, H, C), k (B,) or (1,) float levels, known (B, H, 1) mask or None -> (B, H, C)."""
        emb = self.time_mlp(k)
        if self.cond_channel:
            if known is None:
                known = torch.zeros_like(x[..., :1])
            x = torch.cat([x, known.to(x.dtype)], dim=-1)
        h = x
        skips = []
        for r1, r2, down in self.downs:
            h = r2(r1(h, emb), emb)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, emb), emb)
        for r1, r2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=-1)
            h = up(r2(r1(h, emb), emb))
        return self.final(h)


class HalfUnet(nn.Module):
    """The encoder half of the U-Net plus an MLP head: (B, H, C), k (B,) -> scalar (B,).

    Used for the return energy (kernel 3), with the noise level as input.
    """

    def __init__(
        self, horizon: int, transition_dim: int, channels: tuple[int, ...], time_dim: int = 32,
        kernel: int = 3, n_groups: int = 8, n_timesteps: int = 20,
    ) -> None:
        super().__init__()
        _check_groups(channels, n_groups)
        dims = (transition_dim, *channels)
        self.time_mlp = _time_mlp(time_dim, 1000.0 / n_timesteps)
        self.blocks = nn.ModuleList()
        for i, (ci, co) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(channels) - 1
            self.blocks.append(nn.ModuleList([
                ResidualTemporalBlock(ci, co, time_dim, kernel, n_groups),
                ResidualTemporalBlock(co, co, time_dim, kernel, n_groups),
                TemporalDown(co) if not last else nn.Identity(),
            ]))
        mid = channels[-1]
        mid2 = max(mid // 2, n_groups)
        self.mid1 = ResidualTemporalBlock(mid, mid2, time_dim, kernel, n_groups)
        self.mid_down = TemporalDown(mid2)
        length = horizon
        for _ in range(len(channels) - 1):
            length = (length + 1) // 2
        length = (length + 1) // 2  # mid_down
        fc = mid2 * length
        self.head = nn.Sequential(nn.Linear(fc + time_dim, fc // 2 if fc >= 64 else 32), FastMish(),
                                  nn.Linear(fc // 2 if fc >= 64 else 32, 1))

    def forward(self, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        emb = self.time_mlp(k)
        h = x
        for r1, r2, down in self.blocks:
            h = down(r2(r1(h, emb), emb))
        h = self.mid_down(self.mid1(h, emb))
        emb = emb.expand(h.shape[0], -1)
        return self.head(torch.cat([h.flatten(1), emb], dim=-1)).squeeze(-1)


def mlp(d_in: int, hidden: int, d_out: int, n_hidden: int = 2) -> nn.Sequential:
    """Linear-ReLU MLP with ``n_hidden`` hidden layers of width ``hidden``."""
    layers: list[nn.Module] = []
    d = d_in
    for _ in range(n_hidden):
        layers += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian pi(a|s) = N(mu(s), diag(sigma(s)^2)), two hidden layers.

    Unsquashed on purpose: its log-density is smooth everywhere, so its gradient stays bounded
    when guidance evaluates it on noisy actions outside the action box.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, min_log_std: float = -5.0, max_log_std: float = 2.0) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, hidden, 2 * act_dim)
        self.act_dim, self.min_log_std, self.max_log_std = act_dim, min_log_std, max_log_std

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., obs) -> mean (..., act), log_std (..., act)."""
        mu, log_std = self.trunk(s).chunk(2, dim=-1)
        return mu, log_std.clamp(self.min_log_std, self.max_log_std)

    def log_prob(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(..., obs), (..., act) -> (...,) log pi(a|s), nats."""
        mu, log_std = self(s)
        z = (a - mu) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
