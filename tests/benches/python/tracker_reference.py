"""The deep inertial tracker in PyTorch: the reference that xslider's own model is measured and
checked against.

    pip install torch safetensors                 # safetensors only for load_model()
    python tests/benches/python/tracker_reference.py   # self-test: shapes, 258,242 parameters

Same architecture, parameter names and shapes as the Rust model (`models/src/tracker.rs`,
`config.rs`, `lstm.rs`; docs/models.md, "The tracker"):

    x [B, S * window, channels], the 9 IMU channels, normalised
    g_loc  conv1 .. convN: Conv1d(kernel, 'same' padding) + ReLU over each window, then the mean
           over the window's samples: one summary [conv_channels] per state
    g_ar   lstm: nn.LSTM(conv_channels -> lstm_hidden, lstm_layers, batch_first)
    L      fc_latent: Linear(lstm_hidden -> latent), no activation: z_s
    R      r1: Linear(latent + 2 -> regressor_hidden), ReLU, r2: Linear(-> 2), fed z_s and the
           previous estimate y_{s-1} (y_0 = 0; the feedback is differentiated through)
    heads  cartesian (dx, dy), or polar (dd, dphi = pi * tanh(.))

The defaults are the canonical benchmark configuration (windows of 14 samples, 100 states per
20 s sequence at 70 Hz): 258,242 parameters, the count `models/tests/models.rs` asserts for the
Rust model. Parameter names are PyTorch's own (`conv1.weight`, `lstm.weight_ih_l0`, ...), which
are the names the Rust side writes into its safetensors model files, so
`Tracker().load_state_dict(safetensors.torch.load_file(path))` loads a default-configuration
model as is, and `load_model(path)` loads any tracker file with the configuration in its card.

Like the Rust model, the regressor works in units of `target_scale` (the training targets' RMS
per component): the feedback is the previous estimate in those units and the output is scaled
back to metres (and radians). `target_scale` is a non-persistent buffer, so it is not part of
the state dict; with the default (1, 1) the model regresses raw values. `scaled_mse` is the loss
both sides train with.

`bench_model.py` beside this file times this model with the protocol of
`cargo run --release -- bench model`.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F

CANONICAL_PARAMETERS = 258_242
CARD_KEY = "xslider.model"  # the safetensors metadata key of a model file's card


@dataclass
class TrackerConfig:
    """The fields and defaults of the Rust `TrackerConfig` (models/src/config.rs)."""

    channels: int = 9
    window: int = 14
    conv_layers: int = 2
    conv_channels: int = 64
    kernel: int = 3
    lstm_layers: int = 2
    lstm_hidden: int = 128
    latent: int = 64
    regressor_hidden: int = 64
    head: str = "cartesian"  # or "polar"
    feedback: bool = True

    def __post_init__(self) -> None:
        if self.head not in ("cartesian", "polar"):
            raise ValueError(f"head `{self.head}`: expected cartesian or polar")
        if self.kernel % 2 == 0:
            raise ValueError(f"kernel {self.kernel} must be odd so that padding keeps the window length")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int" and value < 1:
                raise ValueError(f"{f.name} must be at least 1")

    @classmethod
    def from_dict(cls, values: dict) -> "TrackerConfig":
        """From the `architecture` of a model card (its `kind` key and unknown keys ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


class Tracker(nn.Module):
    def __init__(self, config: TrackerConfig | None = None, regressor: str = "loop"):
        """`regressor`: "loop" concatenates [z_s, y_{s-1}] and applies r1 at every state (the
        plain formulation); "hoisted" applies r1's latent columns to all states in one product
        and keeps only the 2-wide feedback product in the loop (the same arithmetic, reordered,
        as the Rust regressor does)."""
        super().__init__()
        self.config = config = config or TrackerConfig()
        if regressor not in ("loop", "hoisted"):
            raise ValueError(f"regressor `{regressor}`: expected loop or hoisted")
        self.regressor = regressor
        width = config.channels
        for layer in range(1, config.conv_layers + 1):
            conv = nn.Conv1d(width, config.conv_channels, config.kernel, padding=config.kernel // 2)
            self.add_module(f"conv{layer}", conv)
            width = config.conv_channels
        self.lstm = nn.LSTM(config.conv_channels, config.lstm_hidden, config.lstm_layers, batch_first=True)
        self.fc_latent = nn.Linear(config.lstm_hidden, config.latent)
        # r1 always has the 2 feedback inputs (as in Rust); `feedback: false` leaves them unused.
        self.r1 = nn.Linear(config.latent + 2, config.regressor_hidden)
        self.r2 = nn.Linear(config.regressor_hidden, 2)
        self.register_buffer("target_scale", torch.ones(2), persistent=False)

    def convolutions(self) -> list[nn.Conv1d]:
        return [getattr(self, f"conv{layer}") for layer in range(1, self.config.conv_layers + 1)]

    def summaries(self, x: torch.Tensor) -> torch.Tensor:
        """g_loc: x [B, S * window, channels] -> [B, S, conv_channels]."""
        b, t, c = x.shape
        w = self.config.window
        if t % w:
            raise ValueError(f"{t} samples are not a whole number of {w}-sample windows")
        s = t // w
        h = x.reshape(b * s, w, c).transpose(1, 2)  # every window at once: [B*S, C, W]
        for conv in self.convolutions():
            h = F.relu(conv(h))
        return h.mean(dim=2).reshape(b, s, self.config.conv_channels)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """E = g_loc -> g_ar -> L: x -> the latents z [B, S, latent]."""
        states, _ = self.lstm(self.summaries(x))
        return self.fc_latent(states)

    def _units(self, u: torch.Tensor) -> torch.Tensor:
        """r2's output -> the estimate in target-scale units."""
        if self.config.head == "cartesian":
            return u
        dphi = math.pi * torch.tanh(u[:, 1:2]) / self.target_scale[1]
        return torch.cat([u[:, 0:1], dphi], dim=1)

    def regress(self, z: torch.Tensor) -> torch.Tensor:
        """R with its feedback loop: z [B, S, latent] -> [B, S, 2] in physical units."""
        b, s, latent = z.shape
        y = z.new_zeros(b, 2)  # y_0 = 0, in units of the target scale
        out = []
        if self.regressor == "loop":
            for k in range(s):
                feedback = y if self.config.feedback else torch.zeros_like(y)
                y = self._units(self.r2(F.relu(self.r1(torch.cat([z[:, k], feedback], dim=1)))))
                out.append(y)
        else:
            w_z, w_y = self.r1.weight[:, :latent], self.r1.weight[:, latent:]
            pre = F.linear(z, w_z, self.r1.bias)  # [B, S, regressor_hidden], all states at once
            for k in range(s):
                a = pre[:, k] + y @ w_y.t() if self.config.feedback else pre[:, k]
                y = self._units(self.r2(F.relu(a)))
                out.append(y)
        return torch.stack(out, dim=1) * self.target_scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.regress(self.encode(x))


def scaled_mse(prediction: torch.Tensor, target: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """MSE per component in units of `scale` (`train::scaled_mse` on the Rust side)."""
    return (((prediction - target) / scale) ** 2).mean()


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def load_model(path: str, regressor: str = "loop") -> tuple[Tracker, dict]:
    """A tracker model file written by `train-tracker` -> (the model in eval mode, its card).

    The card (JSON in the metadata) gives the architecture, the target scale and the input
    normalisation (`card["normalisation"]`: channels, mean, std), which the caller applies to
    the inputs as `predict` does.
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(path, "pt") as f:
        card = json.loads(f.metadata()[CARD_KEY])
    architecture = card["architecture"]
    if architecture.get("kind") != "tracker":
        raise ValueError(f"{path} holds a `{architecture.get('kind')}` model, not a tracker")
    model = Tracker(TrackerConfig.from_dict(architecture), regressor)
    model.load_state_dict(load_file(path))  # strict: every name and shape must match
    model.target_scale.copy_(torch.tensor(card["target_scale"], dtype=torch.float32))
    return model.eval(), card


def self_test() -> None:
    torch.manual_seed(0)
    model = Tracker()
    count = parameter_count(model)
    assert count == CANONICAL_PARAMETERS, f"{count} parameters, expected {CANONICAL_PARAMETERS}"
    shapes = {name: tuple(p.shape) for name, p in model.named_parameters()}
    assert shapes["conv1.weight"] == (64, 9, 3), shapes["conv1.weight"]
    assert shapes["lstm.weight_ih_l0"] == (512, 64), shapes["lstm.weight_ih_l0"]
    assert shapes["lstm.weight_hh_l1"] == (512, 128), shapes["lstm.weight_hh_l1"]
    assert shapes["r1.weight"] == (64, 66), "latent 64 + the 2-wide feedback"
    assert "target_scale" not in model.state_dict(), "the scale is not a tensor of the model file"
    x = torch.randn(2, 1400, 9)
    assert model.encode(x).shape == (2, 100, 64), "100 states of 14 samples"
    y = model(x)
    assert y.shape == (2, 100, 2), y.shape

    # The two regressor formulations agree, for both heads and a non-unit scale.
    for head in ("cartesian", "polar"):
        loop = Tracker(TrackerConfig(head=head), "loop")
        hoisted = Tracker(TrackerConfig(head=head), "hoisted")
        hoisted.load_state_dict(loop.state_dict())
        for m in (loop, hoisted):
            m.target_scale.copy_(torch.tensor([0.05, 0.1]))
        z = torch.randn(3, 100, 64)
        assert torch.allclose(loop.regress(z), hoisted.regress(z), atol=1e-5), head
        if head == "polar":
            dphi = loop.regress(10 * z)[..., 1]
            assert dphi.abs().max() <= math.pi + 1e-5, "dphi within [-pi, pi]"

    # The feedback carries gradient from a later estimate to an earlier latent, and does not
    # with `feedback: false`.
    for feedback in (True, False):
        m = Tracker(TrackerConfig(feedback=feedback))
        z = torch.randn(2, 100, 64, requires_grad=True)
        (grad,) = torch.autograd.grad(m.regress(z)[:, 5].sum(), z)
        assert (grad[:, 3].abs().sum() > 0).item() == feedback, feedback

    # Every parameter gets a gradient from the loss.
    scale = torch.tensor([0.05, 0.05])
    model.target_scale.copy_(scale)
    scaled_mse(model(x), 0.05 * torch.randn(2, 100, 2), scale).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reaches {missing}"
    print(json.dumps({"self_test": "ok", "parameters": count, "config": asdict(TrackerConfig())}))


if __name__ == "__main__":
    self_test()
