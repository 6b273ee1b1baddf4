"""Makes the small PyTorch files the `nn` tests read (run once, committed):
    ~/.venvs/viper-torch/bin/python nn/tests/data/make_test_files.py
Values are closed-form (v[i] = sin(i + k)), so the tests need no PyTorch.

  sd.pth            torch.save(model.state_dict())       (zip format)
  sd_legacy.pth     the same, _use_new_zipfile_serialization=False
  module.pth        torch.save(model): the whole pickled module, its classes
                    under the authors' module paths (prediction.model...)
  module_cuda.pth   the same, with the storages tagged 'cuda:0' as a GPU save is
  views.pth         dict of tensors sharing one storage: offset, transposed,
                    float64, float16, int64
  expected.safetensors  safetensors.torch.save_file(model.state_dict())
"""
import os, sys, types
import torch
import torch.nn as nn
from safetensors.torch import save_file

HERE = os.path.dirname(os.path.abspath(__file__))

# the authors' class paths, as fake packages, so the pickle records them
for name in ["prediction", "prediction.model", "prediction.model.feats_to_logits"]:
    sys.modules[name] = types.ModuleType(name)

class Flatten(nn.Module):
    def forward(self, x):
        return x.reshape(x.shape[0], -1)

class BottleneckRegressionModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 4, 3, bias=True)
        self.batch_norm1 = nn.BatchNorm2d(4)
        self.relu = nn.ReLU(inplace=True)
        self.flat = Flatten()
        self.mlp = nn.Sequential(nn.Linear(4, 2), nn.BatchNorm1d(2), nn.ReLU(), nn.Dropout(0.2), nn.Linear(2, 3))

mod = sys.modules["prediction.model.feats_to_logits"]
for c in (Flatten, BottleneckRegressionModel):
    c.__module__ = "prediction.model.feats_to_logits"
    setattr(mod, c.__name__, c)

torch.manual_seed(0)
m = BottleneckRegressionModel()
with torch.no_grad():
    for k, (n, t) in enumerate(sorted(m.state_dict().items())):
        if t.dtype.is_floating_point:
            t.copy_(torch.sin(torch.arange(t.numel(), dtype=torch.float64) + k).reshape(t.shape).to(t.dtype))
    m.batch_norm1.num_batches_tracked.fill_(5)
torch.save(m.state_dict(), os.path.join(HERE, "sd.pth"))
torch.save(m.state_dict(), os.path.join(HERE, "sd_legacy.pth"), _use_new_zipfile_serialization=False)
torch.save(m, os.path.join(HERE, "module.pth"))
save_file(m.state_dict(), os.path.join(HERE, "expected.safetensors"))

base = torch.sin(torch.arange(24, dtype=torch.float32))
views = {
    "whole": base,
    "offset": base[5:11],
    "transposed": base[:12].reshape(3, 4).t(),
    "f64": torch.sin(torch.arange(6, dtype=torch.float64) * 0.5),
    "f16": torch.sin(torch.arange(6, dtype=torch.float32)).half(),
    "i64": torch.arange(4, dtype=torch.int64) * 3 - 2,
}
torch.save(views, os.path.join(HERE, "views.pth"))
print("ok")

# as if saved from a GPU: the storages' location tag is 'cuda:0' (what
# torch.save records for CUDA tensors); readers must ignore it
import torch.serialization as ser
_orig = ser.location_tag
ser.location_tag = lambda storage: "cuda:0"
try:
    torch.save(m, os.path.join(HERE, "module_cuda.pth"))
finally:
    ser.location_tag = _orig
print("ok (cuda-tagged)")
