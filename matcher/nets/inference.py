"""The network as a fast batch function for template features (``matcher.index``).

On the CPU the model is traced and frozen with TorchScript (``torch.jit.trace`` +
``torch.jit.freeze``): batch norms fold into the convolutions and oneDNN fuses what it can.
Measured on 2 cores, the shipped ``lite0`` at 224 px, batches of 64: eager float32 29 templates/s,
frozen float32 43 (the same features within 1e-5 relative), frozen bfloat16 autocast 62 (4.5 %
relative difference of the features; ``precision="bfloat16"``, chosen per run), on a CPU with
bfloat16 units. Smaller batches are faster on the CPU (``forward_batch``). Other devices,
and models that do not trace, run eagerly.

Input (B, 3, S, S) float32 RGB in [0, 1] as the model's own ``forward``; output its features.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import torch

PRECISIONS = ("float32", "bfloat16")


def forward_batch(size: int, device="cpu") -> int:
    """Images per forward when the caller does not say: 64 on a GPU; on the CPU
    32 x (56 / size)^2, between 1 and 64 (2 at 224 px, 24 at 64 px), so that one layer's
    activations stay near the cache. Measured on 2 cores (``python benchmarks/feature_batch.py``,
    the network as ``matcher.index`` runs it): the shipped ``lite0`` at 224 px 75-90 templates/s
    in batches of 2, 52 in batches of 4, 23 in batches of 64 (the first convolution's output
    alone is 103 MB at 64); the Base network at 64 px 2,270 templates/s at 24, 2,230 at 64."""
    if str(device).startswith("cuda"):
        return 64
    return max(1, min(64, round(32 * (56 / int(size)) ** 2)))


def _flushing() -> bool:
    """Whether this CPU flushes subnormal floats to zero now (a 1e-39 product reads as 0)."""
    return float((torch.full((1,), 1e-39) * 1.0).item()) == 0.0


@contextlib.contextmanager
def flushed_denormals():
    """Flush subnormal floats to zero while the trunk runs (``torch.set_flush_denormal``; x86
    FTZ/DAZ), then restore the previous state.

    Why: the ImageNet Lite0 trunk produces subnormal activations (|x| < 1.2e-38) and x86 cores
    compute on them 10-100x slower: one 224 px image took 1.1 s instead of 13 ms on 2 cores once
    they appeared (after a batch of 16). Values change by less than 1.2e-38. Scoped, because the
    flag is process-wide CPU state that other code relies on (numpy's and hypothesis's
    subnormals; left on, it broke the property tests of the pose geometry)."""
    before = _flushing()
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if not before:
            torch.set_flush_denormal(False)


def _autocast(precision: str, device: str):
    if precision == "bfloat16":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def inference_forward(model: torch.nn.Module, precision: str = "float32",
                      device: str = "cpu") -> Callable[[torch.Tensor], torch.Tensor]:
    """A no-grad batch function equal to ``model(x)`` (float32) or its bf16-autocast version."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {PRECISIONS}")
    model.eval()
    fn: Callable = model
    if torch.device(device).type == "cpu":
        size = int(model.input_size)
        example = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
        try:
            with warnings.catch_warnings(), torch.inference_mode(), _autocast(precision, device):
                warnings.simplefilter("ignore")  # trace warnings about the input checks
                fn = torch.jit.freeze(torch.jit.trace(model, example))
        except Exception as err:  # noqa: BLE001 - any tracing failure: eager is correct too
            warnings.warn(f"{type(model).__name__}: not traced ({type(err).__name__}: {err}); "
                          f"running eagerly (same features, without the speed-up)", stacklevel=2)
            fn = model

    def forward(x: torch.Tensor) -> torch.Tensor:
        # a traced graph holds tensor ops only: the lite0 trunk's flag is set here again
        with torch.inference_mode(), _autocast(precision, device), flushed_denormals():
            return fn(x)

    return forward
