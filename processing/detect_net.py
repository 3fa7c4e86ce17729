"""The stock-segmentation network of the training recipe (``processing.train_detect``): the U-Net, its
loss, its ONNX export, and the two ways to start from an earlier model: a narrower network's ``.pt``
widened into a wider one (``widen_state``) or a shipped ONNX file's fused weights unfolded back into
the trainable network (``state_from_onnx``). torch is imported only inside the functions that need it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from processing.model_contract import ModelContract
from processing.stages.detect import DetectError

MEAN = (0.5, 0.5, 0.5)
STD = (0.25, 0.25, 0.25)


class TrainError(DetectError):
    """Training could not run (no torch, no data, unreadable labels)."""


def to_input(images: np.ndarray) -> np.ndarray:
    """uint8 [N, h, w, 3] RGB -> float32 NCHW normalised as the contract says."""
    x: Any = images.astype(np.float32) * np.float32(1 / 255)
    x = (x - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


# -- the network --------------------------------------------------------------------------------------

OFFSET_SCALE = 32.0  # the offset channels predict pixels / 32 (keeps the raw outputs near 1)


def _level_channels(base: int) -> tuple[int, int, int, int]:
    return base, base * 2, base * 4, base * 6


def _input_groups(base: int) -> dict[str, tuple[int, ...]]:
    """The channel groups concatenated into each decoder convolution (upsampled, skip)."""
    c1, c2, c3, c4 = _level_channels(base)
    return {
        "u3.0.weight": (c4, c3),
        "u2.0.weight": (c3, c2),
        "u1.0.weight": (c2, c1),
        "head.0.0.weight": (c1, 3),
    }


def widen_state(old: dict[str, Any], net: Any) -> dict[str, Any]:
    """``old`` (a state dict of a narrower ``build_net``) embedded in ``net``'s fresh state so that the
    wider net computes what the narrow one did (Net2WiderNet): old channels keep their weights, new
    channels start from ``net``'s initialisation, and the weights from new channels into old ones are
    zero. Training then grows the new channels from there."""
    new = net.state_dict()
    base_old, base_new = int(old["d1.0.weight"].shape[0]), int(new["d1.0.weight"].shape[0])
    if base_old > base_new:
        raise TrainError(f"cannot narrow a base-{base_old} network to base {base_new}")
    groups_old, groups_new = _input_groups(base_old), _input_groups(base_new)
    out = {}
    for key, t in new.items():
        if key not in old:
            raise TrainError(f"the earlier network has no {key}")
        o = old[key]
        t = t.clone()
        if t.ndim == 0 or o.shape == t.shape:
            out[key] = o.clone()
            continue
        if t.ndim != o.ndim or any(a > b for a, b in zip(o.shape, t.shape, strict=True)):
            raise TrainError(f"{key}: {tuple(o.shape)} does not fit in {tuple(t.shape)}")
        if t.ndim == 1:  # BatchNorm weight, bias and running statistics
            t[: o.shape[0]] = o
        else:  # convolution [out, in, kh, kw]: old inputs land in each concatenated group's first channels
            n_out = o.shape[0]
            t[:n_out] = 0
            src = dst = 0
            for g_old, g_new in zip(groups_old.get(key, (o.shape[1],)), groups_new.get(key, (t.shape[1],)),
                                    strict=True):  # fmt: skip
                t[:n_out, dst : dst + g_old] = o[:, src : src + g_old]
                src, dst = src + g_old, dst + g_new
        out[key] = t
    return out


def build_net(base: int = 16) -> Any:
    """A small U-Net: 4 levels (1/2 .. 1/16, the last dilated), bilinear upsampling, a light head at the
    working resolution that also sees the input image (sharp edges). Four output channels: stock logit,
    centre heatmap (linear), offset x and y (/ OFFSET_SCALE). ~0.4 M parameters at base 16."""
    import torch
    from torch import nn
    from torch.nn import functional as F  # noqa: N812

    def block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    c1, c2, c3, c4 = _level_channels(base)

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.d1 = block(3, c1, 2)  # 1/2
            self.d2 = nn.Sequential(block(c1, c2, 2), block(c2, c2))  # 1/4
            self.d3 = nn.Sequential(block(c2, c3, 2), block(c3, c3))  # 1/8
            self.d4 = nn.Sequential(
                block(c3, c4, 2), block(c4, c4, dilation=2), block(c4, c4, dilation=4)
            )  # 1/16
            self.u3 = block(c4 + c3, c3)
            self.u2 = block(c3 + c2, c2)
            self.u1 = block(c2 + c1, c1)
            self.head = nn.Sequential(block(c1 + 3, 12), nn.Conv2d(12, 4, 1))

        @staticmethod
        def up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            e1 = self.d1(x)
            e2 = self.d2(e1)
            e3 = self.d3(e2)
            e4 = self.d4(e3)
            y = self.u3(torch.cat([self.up(e4, e3), e3], 1))
            y = self.u2(torch.cat([self.up(y, e2), e2], 1))
            y = self.u1(torch.cat([self.up(y, e1), e1], 1))
            return self.head(torch.cat([self.up(y, x), x], 1))  # [N, 4, h, w]

    return UNet()


def _import_torch() -> Any:
    try:
        import torch
    except ImportError as err:
        raise TrainError("training needs torch: pip install 'vinemap[train]' (torch==2.13.0)") from err
    return torch


HARD_PIXEL_SHARE = 0.05  # the mask loss adds the mean BCE of each image's hardest 5 % of pixels
CENTRE_PEAK_WEIGHT = 4.0  # heatmap errors near a centre count up to 1 + this (small stocks' peaks)
OFFSET_LOSS_WEIGHT = 0.04  # per pixel of L1: the votes decide more of the grouping than the peaks do


def _loss(torch: Any, y: Any, mask: Any, heat: Any, off: Any) -> tuple[Any, Any, Any]:
    """Mask: BCE + BCE of the hardest pixels + soft Dice (stocks are a small share of the picture; Dice
    keeps thin arms in play, the hard pixels are posts, trunk shadows and edges that a mean BCE forgives).
    Centre: MSE x 200 on the heatmap, weighted up near the centres (a missing peak merges its stock
    into a neighbour); offsets: L1 x OFFSET_LOSS_WEIGHT in pixels, weighted by ``off``'s third channel
    (``offset_weights``: pixels and stocks in equal parts)."""
    logits = y[:, :1]
    per_px = torch.nn.functional.binary_cross_entropy_with_logits(logits, mask, reduction="none").flatten(1)
    k = max(1, int(HARD_PIXEL_SHARE * per_px.shape[1]))
    bce = per_px.mean() + torch.topk(per_px, k, dim=1).values.mean()
    p = torch.sigmoid(logits)
    inter = (p * mask).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum(dim=(1, 2, 3)) + mask.sum(dim=(1, 2, 3)) + 1)
    heat_loss = 200.0 * torch.mean((y[:, 1:2] - heat) ** 2 * (1 + CENTRE_PEAK_WEIGHT * heat))
    weight = off[:, 2:3]
    l1 = (torch.abs(y[:, 2:4] * OFFSET_SCALE - off[:, :2]) * weight).sum() / weight.sum().clamp(min=1e-6)
    return bce + dice.mean(), heat_loss, OFFSET_LOSS_WEIGHT * l1


# -- export -------------------------------------------------------------------------------------------


def export_onnx(
    net: Any, path: str | Path, contract: ModelContract, sample: np.ndarray | None = None
) -> Path:
    """Export ``net`` (4 raw channels) as an ONNX probability model with centre/offset grouping and
    ``contract`` in its metadata; check that
    onnxruntime agrees with torch on ``sample`` before the file replaces ``path``."""
    import warnings

    import onnx
    import onnxruntime as ort

    torch = _import_torch()

    class Heads(torch.nn.Module):  # type: ignore[name-defined]
        def __init__(self, inner: Any) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, x: Any) -> Any:
            y = self.inner(x)
            return torch.sigmoid(y[:, 0:1]), y[:, 1:2].clamp(0, 1), y[:, 2:4] * OFFSET_SCALE

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    wrapped = Heads(net).eval()
    dummy = torch.zeros(1, 3, contract.height, contract.width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped, (dummy,), str(tmp), dynamo=False, opset_version=17, input_names=["image"],
            output_names=["prob", "center", "offset"], do_constant_folding=True,
            dynamic_axes={"image": {0: "n"}, "prob": {0: "n"}, "center": {0: "n"}, "offset": {0: "n"}},
        )  # fmt: skip
    model = onnx.load(str(tmp))
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, contract.to_metadata())
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    if sample is not None and len(sample):
        x = to_input(sample)
        with torch.no_grad():
            want = [t.numpy() for t in wrapped(torch.from_numpy(x))]
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        got = sess.run(["prob", "center", "offset"], {"image": x})
        err = max(
            float(np.abs(g - w).max() / max(1.0, np.abs(w).max())) for g, w in zip(got, want, strict=True)
        )
        if err > 1e-3:
            tmp.unlink()
            raise TrainError(f"onnxruntime disagrees with torch after export (max error {err:.2e})")
    os.replace(tmp, path)
    return path


def onnx_base(path: str | Path) -> int:
    """The ``--width`` (channels of the first level) of an exported ``build_net`` ONNX file."""
    import onnx

    model = onnx.load(str(path))
    inits = {i.name: i for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Conv" and node.input[1] in inits:
            return int(inits[node.input[1]].dims[0])
    raise TrainError(f"{path} has no convolution: not a vinemap U-Net export")


def state_from_onnx(path: str | Path, net: Any, images: Iterable[np.ndarray]) -> dict[str, Any]:
    """A state dict for ``net`` (``build_net`` of the ONNX file's base) that computes what the exported
    model does. The export folded each BatchNorm into its convolution (weight and bias); the
    convolutions are taken back in graph order, and each BatchNorm is set so that, on the statistics
    of its input over ``images`` (uint8 working-size batches), it adds the folded bias and nothing else:
    mean and variance those statistics, scale sqrt(var + eps), shift mean + bias. Training mode then
    normalises with batch statistics close to those, so fine-tuning starts from the shipped model's
    function instead of from a network whose BatchNorm has forgotten its scale."""
    import onnx
    from onnx import numpy_helper

    torch = _import_torch()
    model = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    mods = [(name, m) for name, m in net.named_modules() if isinstance(m, torch.nn.Conv2d)]
    if len(convs) != len(mods):
        raise TrainError(
            f"{path} has {len(convs)} convolutions, the base-{onnx_base(path)} network {len(mods)}"
        )
    named = dict(net.named_modules())
    state = {k: v.clone() for k, v in net.state_dict().items()}
    bns: dict[str, Any] = {}
    for node, (name, conv) in zip(convs, mods, strict=True):
        w = inits.get(node.input[1])
        b = inits.get(node.input[2]) if len(node.input) > 2 else None
        if w is None or tuple(w.shape) != tuple(conv.weight.shape):
            raise TrainError(
                f"{path}: convolution {node.name} does not fit {name} {tuple(conv.weight.shape)}"
            )
        state[f"{name}.weight"] = torch.from_numpy(w.copy())
        bn_name = name.rsplit(".", 1)[0] + "." + str(int(name.rsplit(".", 1)[1]) + 1)
        if isinstance(named.get(bn_name), torch.nn.BatchNorm2d):
            bns[bn_name] = torch.from_numpy((b if b is not None else np.zeros(w.shape[0], np.float32)).copy())
        elif b is not None:
            state[f"{name}.bias"] = torch.from_numpy(b.copy())
    for bn_name, bias in bns.items():  # identity BatchNorm plus the folded bias, for the statistics pass
        eps = named[bn_name].eps
        state.update({f"{bn_name}.running_mean": torch.zeros_like(bias), f"{bn_name}.weight": torch.ones_like(bias),
                      f"{bn_name}.running_var": torch.full_like(bias, 1 - eps), f"{bn_name}.bias": bias})  # fmt: skip
    net.load_state_dict(state)
    return _calibrate_batchnorm(torch, net, state, bns, images)


def _calibrate_batchnorm(torch: Any, net: Any, state: dict[str, Any], bns: dict[str, Any],
                         images: Iterable[np.ndarray]) -> dict[str, Any]:  # fmt: skip
    named = dict(net.named_modules())
    sums: dict[str, list[Any]] = {k: [0.0, 0.0, 0] for k in bns}

    def hook(name: str) -> Any:
        def record(_m: Any, inp: Any, _out: Any) -> None:
            x = inp[0].detach().double()
            s = sums[name]
            s[0] = s[0] + x.sum(dim=(0, 2, 3))
            s[1] = s[1] + (x * x).sum(dim=(0, 2, 3))
            s[2] += x.shape[0] * x.shape[2] * x.shape[3]

        return record

    handles = [named[k].register_forward_hook(hook(k)) for k in bns]
    net.eval()
    with torch.no_grad():
        for batch in images:
            net(torch.from_numpy(to_input(batch)))
    for h in handles:
        h.remove()
    for name, bias in bns.items():
        total, sq, n = sums[name]
        if n == 0:
            raise TrainError("no images to take the BatchNorm statistics from")
        mean = (total / n).float()
        var = (sq / n - (total / n) ** 2).clamp(min=0).float()
        eps = named[name].eps
        state.update({f"{name}.running_mean": mean, f"{name}.running_var": var,
                      f"{name}.weight": torch.sqrt(var + eps), f"{name}.bias": mean + bias})  # fmt: skip
    net.load_state_dict(state)
    return state
