"""Compact bilinear pooling (Gao et al., CVPR 2016) and the similarity re-ranker.

Ji et al., Sec. III-E: each classification feature F (n-d) is projected by a Count Sketch
Psi to m dimensions; two sketches are fused by ``FFT^-1(FFT(Psi(a)) * FFT(Psi(b)))`` (their
circular convolution, the sketch of the outer product a b^T); a 3-layer MLP g_tau turns the
fused m-d vector into a similarity logit S.

The Count Sketch hashes h: [n] -> [m] and signs s: [n] -> {-1, +1} are fixed random buffers
(saved in the state dict); the projection is a dense (n, m) matmul (sparse in content), which
exports to ONNX as a plain MatMul. The FFTs use ``torch.fft.rfft/irfft`` (real input, length m).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


class CompactBilinearPooling(nn.Module):
    """Count Sketch + FFT fusion of two n-d vectors into one m-d vector.

    Args:
        in_dim: n, size of each input feature.
        out_dim: m, sketch size.
        seed: seed of the hashes and signs (a ``torch.Generator`` on CPU, so reproducible).

    ``forward(a (..., n), b (..., n)) -> (..., m)``, computed in float32.
    """

    def __init__(self, in_dim: int, out_dim: int, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(int(seed))
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.register_buffer("hash_a", torch.randint(out_dim, (in_dim,), generator=g))
        self.register_buffer("sign_a", torch.randint(2, (in_dim,), generator=g).float() * 2 - 1)
        self.register_buffer("hash_b", torch.randint(out_dim, (in_dim,), generator=g))
        self.register_buffer("sign_b", torch.randint(2, (in_dim,), generator=g).float() * 2 - 1)
        self.register_buffer("sketch_a", self._matrix(self.hash_a, self.sign_a), persistent=False)
        self.register_buffer("sketch_b", self._matrix(self.hash_b, self.sign_b), persistent=False)

    def _matrix(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        m = torch.zeros(self.in_dim, self.out_dim, device=h.device)
        m[torch.arange(self.in_dim, device=h.device), h] = s
        return m

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        # rebuild the dense projections from the loaded hashes and signs
        self.sketch_a = self._matrix(self.hash_a, self.sign_a)
        self.sketch_b = self._matrix(self.hash_b, self.sign_b)

    def sketch(self, x: torch.Tensor, which: str = "a") -> torch.Tensor:
        """Count Sketch Psi(x): (..., n) -> (..., m); y[h[i]] += s[i] * x[i]."""
        mat = self.sketch_a if which == "a" else self.sketch_b
        return torch.matmul(x.float(), mat)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=a.device.type, enabled=False):
            pa = torch.fft.rfft(self.sketch(a, "a"), dim=-1)
            pb = torch.fft.rfft(self.sketch(b, "b"), dim=-1)
            return torch.fft.irfft(pa * pb, n=self.out_dim, dim=-1)


class Reranker(nn.Module):
    """CBP fusion + 3-layer MLP similarity g_tau (Ji et al., Sec. III-E).

    The fused vector is scaled by sqrt(m) (unit-norm inputs give entries of order 1/sqrt(m)).

    - ``forward(q (B, F), c (B, K, F)) -> logits (B, K)``: query against K candidates each.
    - ``pair(a (B, F), b (B, F)) -> logits (B,)``: a = query-branch, b = database-branch feature.
    """

    def __init__(
        self,
        in_dim: int,
        sketch_dim: int,
        hidden: list[int],
        seed: int = 0,
        init: str = "trace",
        init_gain: float = 8.0,
    ):
        super().__init__()
        self.cbp = CompactBilinearPooling(in_dim, sketch_dim, seed=seed)
        h1, h2 = int(hidden[0]), int(hidden[1])
        self.mlp = nn.Sequential(
            nn.Linear(sketch_dim, h1),
            nn.ReLU(inplace=True),
            nn.Linear(h1, h2),
            nn.ReLU(inplace=True),
            nn.Linear(h2, 1),
        )
        self.scale = math.sqrt(sketch_dim)
        if init == "trace":
            self.init_trace_readout(init_gain)
        elif init != "random":
            raise ValueError(f"init={init!r}: expected 'trace' or 'random'")

    @torch.no_grad()
    def trace_readout(self) -> torch.Tensor:
        """(m,) weights w with ``w . CBP(a, b) = sum_i a_i b_i`` up to hash collisions.

        The Count Sketch of the outer product puts the diagonal term a_i b_i at position
        (h_a(i) + h_b(i)) mod m with sign s_a(i) s_b(i); summing those entries reads the trace,
        i.e. the dot product of the two features.
        """
        c = self.cbp
        w = torch.zeros(c.out_dim, device=c.hash_a.device)
        w.index_add_(0, (c.hash_a + c.hash_b) % c.out_dim, c.sign_a * c.sign_b)
        return w

    @torch.no_grad()
    def init_trace_readout(self, gain: float = 8.0) -> None:
        """Start g_tau as ``gain * (cos(a, b) - 0.5)``, a similarity the BCE loss can refine.

        Two units of each hidden layer carry +x and -x through the ReLUs (their difference is
        x); the other units keep PyTorch's random initialisation, and their output weights start
        at zero. A randomly initialised MLP
        on the sketch takes thousands of steps to find the trace (not in the paper; measured
        in docs/training.md).
        """
        l1, l2, l3 = self.mlp[0], self.mlp[2], self.mlp[4]
        if l1.out_features < 2 or l2.out_features < 2:
            return
        w = self.trace_readout() / self.scale  # the fused vector is scaled by sqrt(m)
        l1.weight[:2] = torch.stack([w, -w])
        l1.bias[:2] = 0.0
        l2.weight[:2] = 0.0
        l2.weight[0, :2] = torch.tensor([1.0, -1.0])
        l2.weight[1, :2] = torch.tensor([-1.0, 1.0])
        l2.bias[:2] = 0.0
        l2.weight[2:, :2] = 0.0  # the other units do not see the readout at the start
        l3.weight.zero_()  # the other paths start silent (they learn from the first step)
        l3.weight[0, :2] = torch.tensor([gain, -gain])
        l3.bias.fill_(-0.5 * gain)

    def pair(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        fused = self.cbp(a, b) * self.scale
        return self.mlp(fused.to(self.mlp[0].weight.dtype)).squeeze(-1)

    def forward(self, q: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        qe = q.unsqueeze(1).expand(-1, c.shape[1], -1)
        return self.pair(qe, c)


class DenseReranker(nn.Module):
    """The :class:`Reranker`'s function with its FFTs folded into matrix products (for export).

    Every step from the two features to the MLP's first hidden layer is linear in each input:
    the Count Sketch, the real DFT, the inverse real DFT and the first ``Linear``. So

        rfft(Psi_a(q)) = q A,   rfft(Psi_b(c)) = c B      (A, B: (F, m//2+1) complex)
        h1 = Re(irfft(qA * cB)) * sqrt(m) W1^T + b1 = Re(P) G_re + Im(P) G_im + b1

    with ``P = qA * cB`` (element-wise, complex) and ``G`` the inverse DFT times ``W1``, scaled.
    The matrices are computed once here in float64. The ONNX graph is then MatMul and Mul
    nodes only: no ``DFT``, whose ONNX Runtime kernel took ~80 % of the reranker's time (~0.04
    ms a candidate with ``lite``; docs/service.md). The function is the same up to float32
    rounding; ``forward(q (B, F), c (B, K, F)) -> logits (B, K)``.
    """

    def __init__(self, reranker: Reranker):
        super().__init__()
        cbp, mlp = reranker.cbp, reranker.mlp
        m = int(cbp.out_dim)
        h = m // 2 + 1
        n = torch.arange(m, dtype=torch.float64)
        k = torch.arange(h, dtype=torch.float64)
        ang = 2 * math.pi * torch.outer(n, k) / m  # (m, h)
        cos, sin = torch.cos(ang), torch.sin(ang)
        sa, sb = cbp.sketch_a.double().cpu(), cbp.sketch_b.double().cpu()
        # rfft: X_k = sum_n x_n exp(-2 pi i k n / m)
        self.register_buffer("a_re", (sa @ cos).float())
        self.register_buffer("a_im", (-(sa @ sin)).float())
        self.register_buffer("b_re", (sb @ cos).float())
        self.register_buffer("b_im", (-(sb @ sin)).float())
        # irfft (n = m): x_n = (1/m) sum_k c_k (Re P_k cos - Im P_k sin), c_0 = c_{m/2} = 1
        c = torch.full((h,), 2.0, dtype=torch.float64)
        c[0] = 1.0
        if m % 2 == 0:
            c[-1] = 1.0
        inv_re = (c[:, None] * cos.T) / m  # (h, m)
        inv_im = -(c[:, None] * sin.T) / m
        first = mlp[0]
        w1 = first.weight.detach().double().cpu().T * reranker.scale  # (m, h1)
        self.register_buffer("g_re", (inv_re @ w1).float())
        self.register_buffer("g_im", (inv_im @ w1).float())
        self.register_buffer("b1", first.bias.detach().float().cpu().clone())
        self.rest = copy.deepcopy(mlp[1:]).float().cpu()
        self.to(first.weight.device)

    def forward(self, q: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        q, c = q.float(), c.float()
        qr, qi = (q @ self.a_re).unsqueeze(1), (q @ self.a_im).unsqueeze(1)  # (B, 1, h)
        cr, ci = c @ self.b_re, c @ self.b_im  # (B, K, h)
        p_re = qr * cr - qi * ci
        p_im = qr * ci + qi * cr
        h1 = p_re @ self.g_re + p_im @ self.g_im + self.b1
        return self.rest(h1).squeeze(-1)
