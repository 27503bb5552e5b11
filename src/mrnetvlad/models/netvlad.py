"""The MultiRes-NetVLAD layer (paper eq. 5-6) and the SPC variant.

One vocabulary of K centres is shared by every resolution. For each level l the soft-assignment
``S^l = softmax_k(w_k . x + b_k)`` weighs the residuals to each centre; the residuals are summed
over every position of every level, intra-normalised per centre, then L2-normalised. The
descriptor has K * D entries whatever the number of levels. :class:`ScaleSpecificNetVLAD` is the
supplementary ablation: one such layer per level, each with its own vocabulary.

The residual sum is computed without a (B, K, D, N) tensor:
``sum_n a_kn (x_n - c_k) = (A X^T)_k - (sum_n a_kn) c_k``: one batched matrix product per level.
The same descriptor written the simple way (concatenate the levels, assign, one residual tensor
per centre) is :func:`mrnetvlad.models.reference.reference_mrnetvlad`: read it first; the tests
check that this layer gives the same descriptors.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.spc import SPC_GRIDS, spc_atoms
from mrnetvlad.models.spc import spc_num_regions as spc_num_regions  # re-exported

SPC_SCALE_SPECIFIC = "BR+SPC: not defined for a scale-specific vocabulary (use BR or BR+MLR)"
#: Pyramid levels with at most this many positions are aggregated together (one concatenated
#: block): below it a level costs per-op overhead, not FLOPs (640x480 L=10: levels l >= 3).
SMALL_LEVEL_POSITIONS = 256
#: Channels per block of the sum of squares behind the input norms (see ``_position_norms``).
NORM_CHANNELS = 64


def _recording(*tensors: torch.Tensor) -> bool:
    """Whether autograd records ops on these tensors (then nothing may be updated in place)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _scaled(t: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``t * scale``, written into ``t`` when no graph is recorded (saves a (B, K, N) tensor);
    out of place under autograd, where softmax's backward still needs its output."""
    return t * scale if _recording(t, scale) else t.mul_(scale)


class MultiResNetVLAD(nn.Module):
    """NetVLAD pooling over the union of the features of several pyramid levels.

    With ``normalize_input`` (the default) equal, to float rounding, to
    :func:`mrnetvlad.models.reference.reference_mrnetvlad` given ``conv.weight.flatten(1)``,
    ``conv.bias`` and ``centroids``.

    Args:
        num_clusters: K, the vocabulary size (64 in the paper).
        dim: D, the feature dimension (512 for VGG-16 conv5_3).
        normalize_input: L2-normalise each local feature before assignment (NetVLAD does).
        bias: give the 1x1 assignment conv a bias ("vladv2"); the reference's default "vladv1"
            init has none.
    """

    def __init__(self, num_clusters: int = 64, dim: int = 512, normalize_input: bool = True, bias: bool = False) -> None:
        super().__init__()
        if num_clusters < 1 or dim < 1:
            raise MRNetVLADError(f"netvlad: num_clusters and dim must be >= 1, got {num_clusters}, {dim}")
        self.num_clusters = num_clusters
        self.dim = dim
        self.normalize_input = normalize_input
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=bias)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))
        self.register_buffer("initialised", torch.tensor(False))

    @property
    def output_dim(self) -> int:
        return self.num_clusters * self.dim

    # -- vocabulary ---------------------------------------------------------------------------
    def init_from_clusters(self, centroids: np.ndarray, descriptors: np.ndarray | None = None, alpha: float | None = None) -> float:
        """NetVLAD's "vladv1" initialisation from k-means centres of L2-normalised features.

        ``alpha = -log(0.01) / mean(top1 - top2)`` of the dot products between the normalised
        centres and the sampled descriptors (or ``alpha`` as given, e.g. from a cache); the
        assignment weights are ``alpha * c / |c|``. Returns alpha.
        """
        centroids = np.asarray(centroids, dtype=np.float32)
        if centroids.shape != (self.num_clusters, self.dim):
            raise MRNetVLADError(
                f"vocabulary: centroids have shape {centroids.shape}, expected ({self.num_clusters}, {self.dim})"
            )
        if not np.isfinite(centroids).all():
            raise MRNetVLADError("vocabulary: centroids contain NaN or inf")
        unit = centroids / np.maximum(np.linalg.norm(centroids, axis=1, keepdims=True), 1e-12)
        if alpha is None:
            descriptors = np.asarray(descriptors if descriptors is not None else np.zeros((0, self.dim)), dtype=np.float32)
            if descriptors.ndim != 2 or descriptors.shape[0] == 0 or descriptors.shape[1] != self.dim:
                raise MRNetVLADError(
                    f"vocabulary: alpha needs sampled descriptors of shape (N, {self.dim}), got {descriptors.shape}"
                )
            dots = descriptors @ unit.T  # (N, K)
            top2 = -np.partition(-dots, min(1, self.num_clusters - 1), axis=1)[:, :2]
            gap = float(np.mean(top2[:, 0] - top2[:, -1]))
            alpha = -math.log(0.01) / max(gap, 1e-12)
        if not math.isfinite(alpha) or alpha <= 0:
            raise MRNetVLADError(f"vocabulary: alpha must be a positive number, got {alpha}")
        with torch.no_grad():
            self.centroids.copy_(torch.from_numpy(centroids))
            self.conv.weight.copy_(torch.from_numpy(alpha * unit)[:, :, None, None])
            if self.conv.bias is not None:
                self.conv.bias.zero_()
            self.initialised.fill_(True)
        return alpha

    # -- aggregation --------------------------------------------------------------------------
    def _check_map(self, feat: torch.Tensor) -> None:
        if feat.dim() != 4 or feat.shape[1] != self.dim:
            raise MRNetVLADError(f"netvlad: features must be (B, {self.dim}, H, W), got {tuple(feat.shape)}")

    def _features(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Raw (B, D, N) features and the inverse L2 norm (B, N) of each position (None when
        the input is not normalised).

        The aggregation never divides the (B, D, N) features: ``W x/|x| = (W x)/|x|`` and
        ``sum_n a_n x_n/|x_n| = sum_n (a_n/|x_n|) x_n``, so the norms scale the (B, K, N)
        logits and assignments instead (8x fewer elements at K=64, D=512). The norms come from
        a sum of squares over D: torch's ``vector_norm`` over a non-innermost dim is ~6x slower.
        """
        self._check_map(feat)
        return self._position_norms(feat.flatten(2))

    def _position_norms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not self.normalize_input:
            return x, None
        if torch.onnx.is_in_onnx_export():  # ONNX has no vecdot; the graph runtime fuses this itself
            return x, (x * x).sum(1).sqrt().clamp_min(1e-12).reciprocal()
        # the sum of squares runs over blocks of NORM_CHANNELS channels: each block's squares
        # stay in the core's cache instead of one (B, D, N) temporary going out to memory
        blocks = x.split(NORM_CHANNELS, dim=1)
        sumsq = torch.linalg.vecdot(blocks[0], blocks[0], dim=1)
        for block in blocks[1:]:
            sumsq = sumsq + torch.linalg.vecdot(block, block, dim=1)
        return x, sumsq.sqrt().clamp_min(1e-12).reciprocal()  # F.normalize's eps

    def _flatten(self, feat: torch.Tensor) -> torch.Tensor:
        """(B, D, N) features, L2-normalised per position when ``normalize_input``."""
        x, inv = self._features(feat)
        return x if inv is None else x * inv.unsqueeze(1)

    def _assign(self, x: torch.Tensor, inv: torch.Tensor | None) -> torch.Tensor:
        # one batched matrix product (K, D) x (B, D, N): the same as the 1x1 conv, without
        # mkldnn's per-call cost or matmul's copy of x to fold the batch
        weight = self.conv.weight.flatten(1).unsqueeze(0).expand(x.shape[0], -1, -1)
        logits = torch.bmm(weight.to(x.dtype), x)
        if inv is not None:
            logits = _scaled(logits, inv.unsqueeze(1))
        if self.conv.bias is not None:
            logits = logits + self.conv.bias.view(1, -1, 1)
        return torch.softmax(logits, dim=1)

    def soft_assign(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, N) normalised features -> (B, K, N) soft-assignment."""
        return self._assign(x, None)

    def aggregate_assigned(self, a: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Residual sums (B, K, D) from the assignment ``a`` (B, K, N) and features ``x`` (B, D, N).

        ``sum_n a_kn (x_n - c_k) = (a x^T)_k - (sum_n a_kn) c_k``: one matrix product, taken
        transposed as in :meth:`residual_sums`.
        """
        sums = torch.bmm(x, a.transpose(1, 2)).transpose(1, 2)
        return sums - a.sum(-1).unsqueeze(-1) * self.centroids.unsqueeze(0)

    def residual_sums(self, levels: list[torch.Tensor]) -> torch.Tensor:
        """Un-normalised residual sums (B, K, D) over every position of every level (eq. 5-6).

        Per block (a large level, or the small levels together: see ``_grouped``) one assignment
        product and one aggregation product, accumulated into one (B, D, K) sum; the assignment
        masses are summed and the centres subtracted once, at the end:
        ``sum_l (A_l X_l^T) - (sum_l sum_n a_kn) c_k``. The aggregation is computed transposed,
        ``X A^T`` (B, D, K), which reads the (B, D, N) features in their own order (~15% faster
        than ``A X^T`` at P1 sizes).
        """
        if not levels:
            raise MRNetVLADError("netvlad: no feature levels to aggregate")
        sums_dk = mass = None
        for feat in self._grouped(levels):
            x, inv = self._position_norms(feat)
            a = self._assign(x, inv)
            m = a.sum(-1)
            weighted = a if inv is None else _scaled(a, inv.unsqueeze(1))  # a_n / |x_n|
            if sums_dk is None:
                sums_dk, mass = torch.bmm(x, weighted.transpose(1, 2)), m
            else:
                sums_dk, mass = torch.baddbmm(sums_dk, x, weighted.transpose(1, 2)), mass + m
        centred = sums_dk.transpose(1, 2) - mass.unsqueeze(-1) * self.centroids.unsqueeze(0)
        return centred.contiguous()  # (B, K, D) rows: normalize reduces over D, the inner dim

    def _grouped(self, levels: list[torch.Tensor]) -> list[torch.Tensor]:
        """(B, D, N) blocks to aggregate: each large level alone, the small ones concatenated.

        The sums run over positions, so any grouping gives the same result. Small levels
        (l >= 3 of a pyramid) cost per-op overhead rather than FLOPs; one copy of their few
        positions replaces 8 rounds of small ops. Large levels are not copied (a 15 MB copy of
        the base level costs more than it saves).
        """
        for feat in levels:
            self._check_map(feat)
        large = [f.flatten(2) for f in levels if f.shape[-1] * f.shape[-2] > SMALL_LEVEL_POSITIONS]
        small = [f.flatten(2) for f in levels if f.shape[-1] * f.shape[-2] <= SMALL_LEVEL_POSITIONS]
        if len(small) > 1:
            small = [torch.cat(small, dim=2)]
        return large + small

    @staticmethod
    def normalize(vlad: torch.Tensor) -> torch.Tensor:
        """Intra-normalise (per centre, over D), flatten, L2-normalise: (B, ..., K, D) -> (B, K*D*...)."""
        vlad = F.normalize(vlad, p=2, dim=-1)
        return F.normalize(vlad.flatten(1), p=2, dim=1)

    def forward(self, levels: list[torch.Tensor] | torch.Tensor) -> torch.Tensor:
        """MR-NetVLAD descriptor (B, K*D) of one feature map or a list of pyramid levels."""
        if isinstance(levels, torch.Tensor):
            levels = [levels]
        return self.normalize(self.residual_sums(levels))

    # -- spatial pyramid concatenation ---------------------------------------------------------
    def spc_region_sums(self, feat: torch.Tensor, grids: tuple[int, ...] = SPC_GRIDS, regions: str = "cover") -> torch.Tensor:
        """Un-normalised residual sums of every SPC region: (B, R, K, D), R = sum(g*g).

        ``regions`` names how a side is cut (``mrnetvlad.models.spc.SPC_REGION_RULES``): ``"cover"`` at
        ``ceil(r * size / g)``, every position in one region per grid; ``"paper"`` at
        ``r * int(size / g)``, the leftover positions in none (see ``spc.spc_cells``).
        The map is split into *atoms*, the cells between every boundary of every grid; the
        atoms' sums come from one matrix product and each region adds up its atoms. With the
        default rule the grids 1, 2, 4 nest, so the atoms are the 4x4 cells.
        """
        b, _, h, w = feat.shape
        atom_of, member = spc_atoms(h, w, tuple(grids), regions)
        x, inv = self._features(feat)
        a = self._assign(x, inv)  # (B, K, N)
        weighted = a if inv is None else a * inv.unsqueeze(1)  # a_n / |x_n| (see _features)
        n_atoms = member.shape[1]
        onehot = F.one_hot(torch.from_numpy(atom_of).to(feat.device), n_atoms).to(a.dtype)  # (N, A)
        k = self.num_clusters
        # (B, K, A, N) weights of each position for each atom and centre
        ar = weighted.unsqueeze(2) * onehot.t().unsqueeze(0).unsqueeze(0)
        ar = ar.reshape(b, k * n_atoms, -1)
        sums = torch.bmm(ar, x.transpose(1, 2)).view(b, k, n_atoms, self.dim)
        mass = torch.matmul(a, onehot).view(b, k, n_atoms, 1)  # sum_n a_kn per atom
        atoms = (sums - mass * self.centroids.view(1, k, 1, self.dim)).permute(0, 2, 1, 3)  # (B, A, K, D)
        member_t = torch.from_numpy(member).to(device=feat.device, dtype=atoms.dtype)  # (R, A)
        return torch.einsum("ra,bakd->brkd", member_t, atoms)

    def spc(self, feat: torch.Tensor, grids: tuple[int, ...] = SPC_GRIDS, regions: str = "cover") -> torch.Tensor:
        """BR+SPC descriptor (B, R*K*D): each region's VLAD intra-normalised, concatenated, L2.

        A region holding no position is a zero block: a ``"paper"`` cell of a map smaller than its
        grid, or a ``"cover"`` one where the map has fewer positions per side than the finest grid
        (a 3x5 map at 80x60 leaves 4 of the 4x4 cells empty).
        """
        return self.normalize(self.spc_region_sums(feat, grids, regions))


class ScaleSpecificNetVLAD(nn.Module):
    """Scale-specific vocabularies (supplementary table "common_distrib_vocab").

    Level ``l`` of the pyramid has its own :class:`MultiResNetVLAD` of ``K_l`` centres; each
    level's residual sums (its features to its own centres) are intra-normalised per centre, the
    blocks concatenated in pyramid order and L2-normalised once: ``sum(K_l) * D`` entries, the
    size of the shared-vocabulary descriptor when ``sum(K_l) = K``. A level that is not given
    (BR passes only the base level) contributes a zero block, so the size never changes.

    Args:
        level_clusters: ``K_l`` per pyramid level, in pyramid order.
        dim: D.
        base_index: which level is the full-resolution one (what a single map stands for).
        normalize_input, bias: as for :class:`MultiResNetVLAD`, for every level.
    """

    def __init__(self, level_clusters: list[int] | tuple[int, ...], dim: int = 512, base_index: int = 0,
                 normalize_input: bool = True, bias: bool = False) -> None:
        super().__init__()
        level_clusters = [int(k) for k in level_clusters]
        if not level_clusters:
            raise MRNetVLADError("netvlad: scale-specific vocabulary needs at least one level")
        if not 0 <= base_index < len(level_clusters):
            raise MRNetVLADError(f"netvlad: base level {base_index} is not one of the {len(level_clusters)} levels")
        self.pools = nn.ModuleList(MultiResNetVLAD(k, dim, normalize_input, bias) for k in level_clusters)
        self.level_clusters = level_clusters
        self.num_clusters = sum(level_clusters)
        self.dim = dim
        self.base_index = base_index

    @property
    def num_levels(self) -> int:
        return len(self.pools)

    @property
    def output_dim(self) -> int:
        return self.num_clusters * self.dim

    @property
    def initialised(self) -> torch.Tensor:
        """True (a bool tensor, like :class:`MultiResNetVLAD`'s buffer) when every level is."""
        return torch.stack([p.initialised for p in self.pools]).all()

    # -- vocabulary ---------------------------------------------------------------------------
    def init_from_level_clusters(self, centroids: list[np.ndarray], descriptors: list[np.ndarray | None] | None = None,
                                 alphas: list[float | None] | None = None) -> list[float]:
        """Initialise each level from its own k-means centres ("vladv1", per level).

        ``descriptors[l]`` (the features level ``l``'s centres were fitted on) gives its alpha;
        or ``alphas[l]`` as given (e.g. from a cache). Returns the alphas.
        """
        n = self.num_levels
        descriptors = list(descriptors) if descriptors is not None else [None] * n
        alphas = list(alphas) if alphas is not None else [None] * n
        if not (len(centroids) == len(descriptors) == len(alphas) == n):
            raise MRNetVLADError(
                f"vocabulary: scale-specific vocabulary needs {n} levels of centres, got {len(centroids)}"
            )
        return [p.init_from_clusters(c, d, a) for p, c, d, a in zip(self.pools, centroids, descriptors, alphas)]

    def init_from_clusters(self, centroids, descriptors=None, alpha=None) -> float:
        raise MRNetVLADError("vocabulary: a scale-specific vocabulary is initialised per level (init_from_level_clusters)")

    # -- aggregation --------------------------------------------------------------------------
    def _by_level(self, levels, indices) -> list[torch.Tensor | None]:
        if isinstance(levels, torch.Tensor):
            levels, indices = [levels], [self.base_index] if indices is None else indices
        levels = list(levels)
        if indices is None:
            if len(levels) != self.num_levels:
                raise MRNetVLADError(
                    f"netvlad: scale-specific vocabulary expects {self.num_levels} pyramid levels (or the base map), "
                    f"got {len(levels)}"
                )
            indices = range(self.num_levels)
        indices = list(indices)
        if len(indices) != len(levels) or len(set(indices)) != len(indices) or any(
            not 0 <= i < self.num_levels for i in indices
        ):
            raise MRNetVLADError(f"netvlad: level indices {indices} do not fit {len(levels)} maps of {self.num_levels} levels")
        out: list[torch.Tensor | None] = [None] * self.num_levels
        for i, feat in zip(indices, levels):
            out[i] = feat
        if all(f is None for f in out):
            raise MRNetVLADError("netvlad: no feature levels to aggregate")
        return out

    def residual_sums(self, levels: list[torch.Tensor | None] | torch.Tensor, indices: list[int] | None = None) -> torch.Tensor:
        """Un-normalised residual sums (B, sum K_l, D): each level to its own centres, in pyramid
        order; zeros for a level not given (``None`` in ``levels``, or absent from ``indices``)."""
        by_level = self._by_level(levels, indices)
        ref = next(f for f in by_level if f is not None)
        blocks = []
        for pool, feat in zip(self.pools, by_level):
            if feat is None:
                blocks.append(ref.new_zeros(ref.shape[0], pool.num_clusters, self.dim))
            else:
                blocks.append(pool.residual_sums([feat]))
        return torch.cat(blocks, dim=1)

    def forward(self, levels: list[torch.Tensor | None] | torch.Tensor, indices: list[int] | None = None) -> torch.Tensor:
        """Descriptor (B, sum K_l * D) of the pyramid levels (all, in order; or the base map alone;
        or the maps of the levels ``indices``)."""
        return MultiResNetVLAD.normalize(self.residual_sums(levels, indices))

    def spc(self, feat: torch.Tensor, grids: tuple[int, ...] = SPC_GRIDS, regions: str = "cover") -> torch.Tensor:
        raise MRNetVLADError(SPC_SCALE_SPECIFIC)
