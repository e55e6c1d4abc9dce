"""I3D in PyTorch with piergiaj/pytorch-i3d's layout and parameter names, the
reference that vpdd's Rust I3D (crates/models/src/i3d.rs) is tested against.

    python python/i3d_reference.py random OUT.pt [--seed S]
        random weights saved as the released rgb_imagenet.pt is saved (a
        state_dict of the same names and shapes, num_batches_tracked included)
    python python/i3d_reference.py logits WEIGHTS.pt INPUT OUT.f32 --shape B T H W [--u8]
        the time-averaged logits [B, 400] of INPUT: raw little-endian f32
        [B, 3, T, H, W] in [-1, 1], or with --u8 RGB clips [B, T, H, W, 3]
        prepared as FVD prepares them (resized to 224x224, scaled to
        [-1, 1], each frame repeated until a clip has 16 frames or more)

Only torch is needed. The architecture follows Carreira & Zisserman (2017) as
released in piergiaj/pytorch-i3d: TensorFlow-style "SAME" padding with
zeros, batch norm with eps 1e-3, and the 2x7x7 average before the logits.
"""

import argparse
import sys

import torch
import torch.nn.functional as F
from torch import nn

# (name, input channels, branch widths b0 b1a b1b b2a b2b b3b) in order;
# None entries are the max pools between them: (kernel, stride).
MIXED = {
    "Mixed_3b": (192, (64, 96, 128, 16, 32, 32)),
    "Mixed_3c": (256, (128, 128, 192, 32, 96, 64)),
    "Mixed_4b": (480, (192, 96, 208, 16, 48, 64)),
    "Mixed_4c": (512, (160, 112, 224, 24, 64, 64)),
    "Mixed_4d": (512, (128, 128, 256, 24, 64, 64)),
    "Mixed_4e": (512, (112, 144, 288, 32, 64, 64)),
    "Mixed_4f": (528, (256, 160, 320, 32, 128, 128)),
    "Mixed_5b": (832, (256, 160, 320, 32, 128, 128)),
    "Mixed_5c": (832, (384, 192, 384, 48, 128, 128)),
}


def same_pad(x, kernel, stride):
    """Zero padding so that each axis gives ceil(size / stride) outputs."""
    pads = []
    for k, s, n in zip(kernel, stride, x.shape[2:]):
        p = max(k - s, 0) if n % s == 0 else max(k - n % s, 0)
        pads.append((p // 2, p - p // 2))
    (tf, tb), (hf, hb), (wf, wb) = pads
    return F.pad(x, (wf, wb, hf, hb, tf, tb))


class Unit3D(nn.Module):
    def __init__(self, cin, cout, kernel=(1, 1, 1), stride=(1, 1, 1), norm=True, bias=False):
        super().__init__()
        self.kernel, self.stride, self.norm = kernel, stride, norm
        self.conv3d = nn.Conv3d(cin, cout, kernel, stride, padding=0, bias=bias)
        if norm:
            self.bn = nn.BatchNorm3d(cout, eps=1e-3, momentum=0.01)

    def forward(self, x):
        y = self.conv3d(same_pad(x, self.kernel, self.stride))
        return F.relu(self.bn(y)) if self.norm else y


class Inception(nn.Module):
    def __init__(self, cin, c):
        super().__init__()
        self.b0 = Unit3D(cin, c[0])
        self.b1a = Unit3D(cin, c[1])
        self.b1b = Unit3D(c[1], c[2], (3, 3, 3))
        self.b2a = Unit3D(cin, c[3])
        self.b2b = Unit3D(c[3], c[4], (3, 3, 3))
        self.b3b = Unit3D(cin, c[5])

    def forward(self, x):
        pooled = F.max_pool3d(same_pad(x, (3, 3, 3), (1, 1, 1)), (3, 3, 3), (1, 1, 1))
        return torch.cat([self.b0(x), self.b1b(self.b1a(x)), self.b2b(self.b2a(x)), self.b3b(pooled)], 1)


class InceptionI3d(nn.Module):
    def __init__(self, classes=400):
        super().__init__()
        self.Conv3d_1a_7x7 = Unit3D(3, 64, (7, 7, 7), (2, 2, 2))
        self.Conv3d_2b_1x1 = Unit3D(64, 64)
        self.Conv3d_2c_3x3 = Unit3D(64, 192, (3, 3, 3))
        for name, (cin, c) in MIXED.items():
            self.add_module(name, Inception(cin, c))
        self.logits = Unit3D(1024, classes, norm=False, bias=True)

    def forward(self, x):
        pool = lambda x, k, s: F.max_pool3d(same_pad(x, k, s), k, s)
        x = self.Conv3d_1a_7x7(x)
        x = pool(x, (1, 3, 3), (1, 2, 2))
        x = self.Conv3d_2c_3x3(self.Conv3d_2b_1x1(x))
        x = pool(x, (1, 3, 3), (1, 2, 2))
        x = self.Mixed_3c(self.Mixed_3b(x))
        x = pool(x, (3, 3, 3), (2, 2, 2))
        for name in ("Mixed_4b", "Mixed_4c", "Mixed_4d", "Mixed_4e", "Mixed_4f"):
            x = getattr(self, name)(x)
        x = pool(x, (2, 2, 2), (2, 2, 2))
        x = self.Mixed_5c(self.Mixed_5b(x))
        x = F.avg_pool3d(x, (2, 7, 7), (1, 1, 1))
        return self.logits(x).mean(dim=(2, 3, 4))


def randomise(net, seed):
    """Weights that keep activations in a sane range through 20 layers."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in net.state_dict().items():
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("conv3d.weight"):
                fan_in = t[0].numel()
                t.copy_(torch.randn(t.shape, generator=g) * (2.0 / fan_in) ** 0.5)
            elif name.endswith("running_var"):
                t.copy_(0.5 + torch.rand(t.shape, generator=g))
            elif name.endswith("bn.weight"):
                t.copy_(0.8 + 0.4 * torch.rand(t.shape, generator=g))
            else:  # biases and running means
                t.copy_(0.1 * torch.randn(t.shape, generator=g))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("random")
    r.add_argument("out")
    r.add_argument("--seed", type=int, default=0)
    lg = sub.add_parser("logits")
    lg.add_argument("weights")
    lg.add_argument("input")
    lg.add_argument("out")
    lg.add_argument("--shape", type=int, nargs=4, required=True, metavar=("B", "T", "H", "W"))
    lg.add_argument("--u8", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    net = InceptionI3d().eval()
    if a.cmd == "random":
        randomise(net, a.seed)
        torch.save(net.state_dict(), a.out)
        return
    net.load_state_dict(torch.load(a.weights, map_location="cpu", weights_only=True))
    b, t, h, w = a.shape
    raw = bytearray(open(a.input, "rb").read())
    x = torch.frombuffer(raw, dtype=torch.uint8 if a.u8 else torch.float32)
    if x.numel() != b * 3 * t * h * w:
        sys.exit(f"{a.input} holds {x.numel()} values, not {b}x3x{t}x{h}x{w}")
    if a.u8:
        x = x.view(b * t, h, w, 3).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
        x = x.view(b, t, 3, 224, 224).repeat_interleave(-(-16 // t), dim=1).permute(0, 2, 1, 3, 4)
    else:
        x = x.view(b, 3, t, h, w)
    with torch.no_grad():
        y = net(x)
    open(a.out, "wb").write(y.contiguous().numpy().astype("<f4").tobytes())


if __name__ == "__main__":
    main()
