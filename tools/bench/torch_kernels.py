"""PyTorch side of the kernel benchmark: the same GEMM and convolutions as
`cargo bench -p tensor --bench kernels`, same thread count, same timing rule
(median of 11 after one warm-up).  Run with the venv of
../shared/torch-reference/setup.sh:  python tools/bench/torch_kernels.py"""
import sys, time
import torch
import torch.nn.functional as F

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 2
torch.set_num_threads(threads)
REPS = 11


def med(f):
    f()
    ts = []
    for _ in range(REPS):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[REPS // 2]


print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
print(f"{'op':<44} {'ms':>10} {'GFLOP/s':>10}")
def row(name, s, gf):
    print(f"{name:<44} {s*1e3:>10.2f} {gf/s:>10.1f}")

g = torch.Generator().manual_seed(0)
a = torch.randn(1024, 1024, generator=g); b = torch.randn(1024, 1024, generator=g)
with torch.no_grad():
    row("gemm 1024^3", med(lambda: a @ b), 2 * 1024**3 / 1e9)
convs = [
    ("stem 7x7/2 3->64 @448", (1, 3, 448, 448), (64, 3, 7, 7), 2, 3, 1),
    ("1x1 256->128 @112", (1, 256, 112, 112), (128, 256, 1, 1), 1, 0, 1),
    ("3x3 g32 128->128 @112", (1, 128, 112, 112), (128, 4, 3, 3), 1, 1, 32),
    ("3x3 g32 s2 256->256 @112->56", (1, 256, 112, 112), (256, 8, 3, 3), 2, 1, 32),
    ("3x3 dense 256->128 @112", (1, 256, 112, 112), (128, 256, 3, 3), 1, 1, 1),
    ("1x1 2048->2048 @14", (1, 2048, 14, 14), (2048, 2048, 1, 1), 1, 0, 1),
]
for name, xs, ws, s, p, groups in convs:
    x = torch.randn(*xs, generator=g); w = torch.randn(*ws, generator=g) * 0.05
    with torch.no_grad():
        y = F.conv2d(x, w, None, s, p, 1, groups)
        gf = 2 * y.numel() * ws[1] * ws[2] * ws[3] / 1e9
        row(f"{name} fwd", med(lambda: F.conv2d(x, w, None, s, p, 1, groups)), gf)
        xc = x.contiguous(memory_format=torch.channels_last); wc = w.contiguous(memory_format=torch.channels_last)
        row(f"{name} fwd channels-last", med(lambda: F.conv2d(xc, wc, None, s, p, 1, groups)), gf)
    xg = x.clone().requires_grad_(True); wg = w.clone().requires_grad_(True)
    yg = F.conv2d(xg, wg, None, s, p, 1, groups)
    gy = torch.randn(yg.shape, generator=g)
    row(f"{name} bwd dx+dw", med(lambda: torch.autograd.grad(yg, [xg, wg], gy, retain_graph=True)), 2 * gf)
