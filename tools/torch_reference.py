"""A PyTorch ResNet34 with torchvision's module names (no torchvision needed): the weight-import test's
reference and ``bin/benchmark``'s training peer. Imports torch, so only where torch is installed."""

import torch
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + idt)


class TorchResNet34(nn.Module):
    """torchvision.models.resnet34, same module names, returning the pooled L1..L4."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, (n, w) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512))):
            blocks = [BasicBlock(cin if b == 0 else w, w, 2 if (b == 0 and i > 0) else 1) for b in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = w
        self.fc = nn.Linear(512, 1000)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
            feats.append(x.mean(dim=(2, 3)))
        return feats


class TorchLayerwise(nn.Module):
    """The pretraining model in PyTorch for timing: ResNet34 + a 7-output MLP head per stage on [f_db, f_q]."""

    def __init__(self, hidden: int = 128):
        super().__init__()
        self.encoder = TorchResNet34()
        self.heads = nn.ModuleList(nn.Sequential(nn.Linear(2 * w, hidden), nn.ReLU(), nn.Linear(hidden, 7))
                                   for w in (64, 128, 256, 512))

    def forward(self, img_db, img_q):
        n = img_db.shape[0]
        feats = self.encoder(torch.cat([img_db, img_q]))
        return [h(torch.cat([f[:n], f[n:]], 1)) for h, f in zip(self.heads, feats)]


def pretrain_step_rate(batch: int, size: int, median_time, beta: float = 1.0) -> float:
    """Pairs/s of an eager channels-last Adam step of ``TorchLayerwise`` with the L_PL loss of every head."""
    torch.manual_seed(0)
    model = TorchLayerwise().to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    x = [torch.rand(batch, 3, size, size).to(memory_format=torch.channels_last) for _ in range(2)]
    t, q = torch.randn(batch, 3), torch.nn.functional.normalize(torch.randn(batch, 4), dim=1)

    def step():
        opt.zero_grad(set_to_none=True)
        outs = model(*x)
        loss = sum((o[:, :3] - t).norm(dim=1).mean()
                   + beta * (torch.nn.functional.normalize(o[:, 3:], dim=1) - q).norm(dim=1).mean() for o in outs)
        loss.backward()
        opt.step()
        return loss.detach()

    return batch / median_time(step, repeats=3, warmup=1)
