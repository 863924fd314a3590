"""Tactile Forward Model (thesis section 3.2.3, appendices A and B), in one file.

Given c context frames and the robot poses over the whole window (c + h poses: the
ones already reached and the planned ones), predict the next h tactile images.

Per iteration t (frame x_t in, prediction of x_{t+1} out):

    x_t (3, 64, 64)
      -> conv 3->64 5x5, ReLU, maxpool 2 -> conv 64->128 5x5, ReLU, maxpool 2   (128, 16, 16)
      -> ConvLSTM 128 (3x3)                                                  h1 (128, 16, 16)
      -> concat the 12 pose channels (pose_t, pose_{t+1}) tiled to 16x16         (140, 16, 16)
      -> ConvLSTM 140 (3x3)                                                  h2 (140, 16, 16)
      -> conv 140->64 5x5, ReLU, upsample x2 -> conv 64->3 5x5, ReLU, upsample x2  (3, 64, 64)
      -> skip: conv 6->3 5x5 over (decoded, x_t), tanh                   x_{t+1} (3, 64, 64)

Two output stages. ``output="thesis"`` is the thesis's (above), the first stage of the
training recipe (docs/learning.md). The thesis's tanh cannot pass the current frame
through (the dark membrane sits near -1 in [-1, 1], where tanh is flat), so on sim data,
whose frames change little from one to the next, a thesis-output model must redraw the
whole image every step and loses to copying the last frame. ``output="warp"`` (the default,
and the analytic plant's shipped model's) gives the *change* to the current frame and adds what a linear
conv cannot do, move the markers: a head on the decoder's 64 features (conv 64->8 5x5,
upsampled x2) gives, per pixel, a weight for each of the 8 neighbours, and x_{t+1} =
clip(x_t + sum_k w_k (x_t shifted by k - x_t) + skip(decoded, x_t), -1, 1): a local,
data-dependent warp of the current frame (the idea of Finn et al. 2016's DNA transformer),
zero and so "copy last" at initialisation.

``output="denoise"`` is the warp stage on two changes for a camera whose frames are mostly its
own noise (the membrane plant: three quarters of copy-last's error at k = 10 is sensor noise,
docs/experiments.md): the first prediction warps the *mean of the c context frames* (the
noise averaged down) instead of the last one, and every emitted frame is rounded to the
camera's 8-bit grid (an L1 against 8-bit frames is won on the grid: between two grey levels a
prediction pays the fraction on every pixel). The rollout itself carries the unrounded frames;
training passes the gradient through the rounding unchanged (a straight-through estimator),
and keeps the skip conv's image channels at zero, so the change is a function of the decoded
features and the warp alone.
Untrained, it predicts the rounded context mean, a baseline ``tfm-workstation eval`` reports
beside copy-last.

Iterations t = 0 .. c-2 only build up the ConvLSTM state (their outputs are never
used, so the decoder is not run for them); from t = c-1 on each output is a
prediction, and after the context the model's own prediction is the next input
(autoregressive), unless teacher forcing feeds the true frame (training). A window of
c + h frames therefore takes c + h - 1 iterations: 14 for c = 5, h = 10.

Image range: the public interface is [0, 1] in and out. Inside, images live in
[-1, 1] (x * 2 - 1), the range of the final tanh, so the skip connection sees the
input frame in the same range as what it must produce; outputs go back as (y + 1) / 2.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

OUTPUTS = ("thesis", "warp", "denoise")
#: The 8 neighbour offsets (dy, dx) of the warp output, in the order of the warp head's channels.
WARP_OFFSETS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


@dataclass(frozen=True)
class TFMConfig:
    context: int = 5  # c: observed frames that seed the rollout (thesis: 5)
    horizon: int = 10  # h: frames predicted after the context (thesis: 10)
    image_size: int = 64  # square input side, pixels; the encoder divides it by 4
    image_channels: int = 3  # RGB
    enc_channels: tuple[int, int] = (64, 128)  # the two encoder convs' outputs (appendix B)
    dec_channels: int = 64  # first decoder conv's output (appendix B upconv1)
    conv_kernel: int = 5  # encoder / decoder / skip conv kernel (appendix B)
    lstm_kernel: int = 3  # ConvLSTM kernel (appendix B)
    pose_dim: int = 6  # x, y, z, yaw, pitch, roll, min-max scaled
    output: str = "warp"  # output stage: "warp" (the default) | "thesis" | "denoise" (module docstring)

    def __post_init__(self) -> None:
        if self.context < 1 or self.horizon < 1:
            raise ValueError(f"context and horizon must be >= 1, got {self.context}, {self.horizon}")
        if self.image_size % 4 or self.image_size < 8:
            raise ValueError(f"image_size must be a multiple of 4 and >= 8, got {self.image_size}")
        if self.conv_kernel % 2 == 0 or self.lstm_kernel % 2 == 0:
            raise ValueError("kernels must be odd so that 'same' padding keeps the size")
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")

    @property
    def action_channels(self) -> int:
        return 2 * self.pose_dim  # pose at t and pose at t+1

    @property
    def latent_size(self) -> int:
        return self.image_size // 4

    @property
    def window(self) -> int:
        return self.context + self.horizon

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["enc_channels"] = list(self.enc_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TFMConfig:
        known = {f for f in cls.__dataclass_fields__}
        d = dict(d)
        # A folder saved before the output stages existed holds a thesis-output model.
        d.setdefault("output", "thesis")
        if d.get("output_levels", 0) == 0:
            # Folders saved while the (since removed) rounding option existed say "0": off.
            d.pop("output_levels", None)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TFMConfig fields {sorted(unknown)}")
        kwargs = dict(d)
        if "enc_channels" in kwargs:
            kwargs["enc_channels"] = tuple(kwargs["enc_channels"])
        return cls(**kwargs)


def zero_conv(conv: nn.Conv2d) -> None:
    """Weights and bias to zero (an output stage that starts by adding nothing)."""
    with torch.no_grad():
        conv.weight.zero_()
        if conv.bias is not None:
            conv.bias.zero_()


LSTMState = tuple[Tensor, Tensor]  # (h, c), each (B, hidden, S, S)


def _image_channels(t: Tensor) -> Tensor:
    """The skip conv's image input channels (the second half of (decoded, x_t)), as a view."""
    return t[:, t.shape[1] // 2:]


def _without_image_channels(grad: Tensor) -> Tensor:
    """The skip conv's gradient with its image input channels zeroed."""
    grad = grad.clone()
    _image_channels(grad).zero_()
    return grad


class ConvLSTMCell(nn.Module):
    """Appendix A: one conv over (input, h) gives the four gates."""

    def __init__(self, input_dim: int, hidden_dim: int, kernel_size: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.conv = nn.Conv2d(input_dim + hidden_dim, 4 * hidden_dim, kernel_size,
                              padding=kernel_size // 2, bias=True)

    def init_state(self, like: Tensor) -> LSTMState:
        """Zero state ("total ignorance", thesis 3.2.2) for an input like ``like`` (B, C, S, S)."""
        b, _, s, _ = like.shape
        z = like.new_zeros(b, self.hidden_dim, s, s)  # (B, hidden, S, S)
        return z, z

    def forward(self, x: Tensor, state: LSTMState) -> LSTMState:
        h_cur, c_cur = state
        gates = self.conv(torch.cat([x, h_cur], dim=1))  # (B, 4*hidden, S, S)
        i, f, o, g = torch.split(gates, self.hidden_dim, dim=1)  # 4 x (B, hidden, S, S)
        c_next = torch.sigmoid(f) * c_cur + torch.sigmoid(i) * torch.tanh(g)
        h_next = torch.sigmoid(o) * torch.tanh(c_next)
        return h_next, c_next


class TFM(nn.Module):
    def __init__(self, config: TFMConfig | None = None) -> None:
        super().__init__()
        cfg = config or TFMConfig()
        self.config = cfg
        e1, e2 = cfg.enc_channels
        k, pad = cfg.conv_kernel, cfg.conv_kernel // 2
        hidden2 = e2 + cfg.action_channels  # 140: the second ConvLSTM carries the pose channels on
        self.enc1 = nn.Conv2d(cfg.image_channels, e1, k, padding=pad)
        self.enc2 = nn.Conv2d(e1, e2, k, padding=pad)
        self.lstm1 = ConvLSTMCell(e2, e2, cfg.lstm_kernel)
        self.lstm2 = ConvLSTMCell(hidden2, hidden2, cfg.lstm_kernel)
        self.dec1 = nn.Conv2d(hidden2, cfg.dec_channels, k, padding=pad)
        self.dec2 = nn.Conv2d(cfg.dec_channels, cfg.image_channels, k, padding=pad)
        self.skip = nn.Conv2d(2 * cfg.image_channels, cfg.image_channels, k, padding=pad)
        self.pool = nn.MaxPool2d(2, stride=2)
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        if cfg.output in ("warp", "denoise"):
            self.warp = nn.Conv2d(cfg.dec_channels, len(WARP_OFFSETS), k, padding=pad)
            zero_conv(self.warp)
            zero_conv(self.skip)  # zero change to start with: the untrained model copies the last frame
        if cfg.output == "denoise":
            # The skip conv's image channels stay zero: a linear filter of the frame can only blur or
            # rescale it, and each of Adam's steps on those 75 weights per channel changes every
            # pixel by more than the frame's contact change there is to win (docs/models.md).
            self.skip.weight.register_hook(_without_image_channels)

    def zero_skip_image_channels(self) -> None:
        """Set the skip conv's image channels to zero, the ``denoise`` stage's invariant (after
        weights from elsewhere were loaded into it; its gradient hook keeps them there)."""
        with torch.no_grad():
            _image_channels(self.skip.weight).zero_()

    # The three stages are public so that the fast path (workstation/models/inference.py) can
    # compose them differently (e.g. reuse encodings) while computing the same function.

    def encode(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) in [-1, 1] -> (B, 128, H/4, W/4)."""
        x = self.pool(torch.relu(self.enc1(x)))  # (B, 64, H/2, W/2)
        return self.pool(torch.relu(self.enc2(x)))  # (B, 128, H/4, W/4)

    def recur(self, z: Tensor, pose_now: Tensor, pose_next: Tensor,
              state: tuple[LSTMState, LSTMState] | None) -> tuple[Tensor, tuple[LSTMState, LSTMState]]:
        """One step of the two ConvLSTMs; z (B, 128, S, S), poses (B, 6) -> h2 (B, 140, S, S)."""
        if state is None:
            s1, s2 = self.lstm1.init_state(z), self.lstm2.init_state(z)
        else:
            s1, s2 = state
        s1 = self.lstm1(z, s1)
        b, _, s, _ = z.shape
        action = torch.cat([pose_now, pose_next], dim=1)  # (B, 12)
        tiles = action[:, :, None, None].expand(b, action.shape[1], s, s)  # (B, 12, S, S)
        s2 = self.lstm2(torch.cat([s1[0], tiles], dim=1), s2)  # input (B, 140, S, S)
        return s2[0], (s1, s2)

    def decode(self, h2: Tensor, x: Tensor) -> Tensor:
        """h2 (B, 140, S, S) and this iteration's input x (B, 3, H, W) in [-1, 1] -> next frame in [-1, 1]."""
        f = self.up(torch.relu(self.dec1(h2)))  # (B, 64, 2S, 2S)
        y = self.up(torch.relu(self.dec2(f)))  # (B, 3, 4S, 4S) = (B, 3, H, W)
        if self.config.output == "thesis":
            return torch.tanh(self.skip(torch.cat([y, x], dim=1)))  # (B, 3, H, W)
        w = self.up(self.warp(f))  # (B, 8, H, W)
        if torch.is_autocast_enabled(x.device.type):
            # The change is a few 1e-3 of the range, bf16's step near -1: keep this stage fp32.
            with torch.autocast(x.device.type, enabled=False):
                return self._change(y.float(), x.float(), w.float())
        return self._change(y, x, w)

    def first_base(self, context: Tensor) -> Tensor:
        """What the first prediction changes: the last context frame, or with ``denoise`` the
        mean of the c context frames. context (B, c, 3, H, W) in [-1, 1] -> (B, 3, H, W)."""
        return context.mean(dim=1) if self.config.output == "denoise" else context[:, -1]

    def emit(self, pred: Tensor) -> Tensor:
        """The predictions as given out, [-1, 1] in and out: with ``denoise`` on the camera's
        8-bit grid (straight-through: the forward value rounded, the gradient unchanged)."""
        if self.config.output != "denoise":
            return pred
        q = torch.round((pred + 1.0) * 127.5) / 127.5 - 1.0
        return pred + (q - pred).detach()

    def _change(self, y: Tensor, x: Tensor, w: Tensor) -> Tensor:
        """The warp output: x plus its predicted change, clipped to the image range."""
        out = x + self.skip(torch.cat([y, x], dim=1))  # (B, 3, H, W)
        hgt, wid = x.shape[-2:]
        xp = nn.functional.pad(x, (1, 1, 1, 1), mode="replicate")  # (B, 3, H+2, W+2)
        for k, (dy, dx) in enumerate(WARP_OFFSETS):
            shifted = xp[:, :, 1 + dy:1 + dy + hgt, 1 + dx:1 + dx + wid]  # x at (i+dy, j+dx)
            out = out + w[:, k:k + 1] * (shifted - x)
        return torch.clamp(out, -1.0, 1.0)

    def forward(self, frames: Tensor, poses: Tensor, teacher_forcing: bool = False) -> Tensor:
        """frames (B, n, 3, H, W) in [0, 1] with n >= c (n >= c+h-1 for teacher forcing),
        poses (B, c+h, 6) scaled -> predictions (B, h, 3, H, W) in [0, 1] of frames c .. c+h-1."""
        cfg = self.config
        c, h = cfg.context, cfg.horizon
        if frames.ndim != 5 or frames.shape[2:] != (cfg.image_channels, cfg.image_size, cfg.image_size):
            raise ValueError(f"frames must be (B, n, {cfg.image_channels}, {cfg.image_size}, "
                             f"{cfg.image_size}), got {tuple(frames.shape)}")
        b, n = frames.shape[:2]
        if poses.shape != (b, c + h, cfg.pose_dim):
            raise ValueError(f"poses must be (B={b}, {c + h}, {cfg.pose_dim}), got {tuple(poses.shape)}")
        need = c + h - 1 if teacher_forcing else c
        if n < need:
            raise ValueError(f"{'teacher forcing' if teacher_forcing else 'prediction'} needs >= {need} "
                             f"frames, got {n}")
        x_all = frames * 2.0 - 1.0  # (B, n, 3, H, W) in [-1, 1]
        state: tuple[LSTMState, LSTMState] | None = None
        outputs: list[Tensor] = []
        prev = x_all[:, 0]
        for t in range(c + h - 1):
            x = x_all[:, t] if (t < c or teacher_forcing) else prev  # (B, 3, H, W)
            h2, state = self.recur(self.encode(x), poses[:, t], poses[:, t + 1], state)
            if t >= c - 1:
                base = self.first_base(x_all[:, :c]) if t == c - 1 else x
                prev = self.decode(h2, base)
                outputs.append(prev)
        pred = self.emit(torch.stack(outputs, dim=1))  # (B, h, 3, H, W) in [-1, 1]
        return (pred + 1.0) * 0.5
