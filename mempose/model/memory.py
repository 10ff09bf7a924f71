"""MemPose's category-aware memory (paper section 3.2): entries, update rules, attention read, gate.

Conventions
-----------
* ``bank``: (K, L, D) float32 buffer, one row block per category (K categories, L entries, D = entry
  width). ``fill``: (K,) int64, how many entries of each category have been pushed so far (saturates
  at L). ``fifo_ptr``: (K,) int64, the slot the FIFO rule overwrites next. All three are registered
  buffers: saved and restored with the state dict, never seen by the optimizer.
* A category is *warm* once ``fill[c] == L``. Until then every incoming entry is pushed into the next
  free slot and both update and read are off for that category (the read returns F_global unchanged).
* One call of :meth:`CategoryMemory.update` takes a batch of entries and applies them **one after the
  other in batch order**; the read of the same forward pass then uses the bank after all of them
  (update before read, the paper's "pre-update"). A second implementation (the NumPy ``MemoryBank``)
  reproduces this exactly from the same noise.
* Randomness comes only from ``noise``: a (B, L) tensor of uniform samples in (0, 1), one row per
  incoming entry, drawn from a ``torch.Generator`` when not given. ``merge_gumbel`` uses the whole row
  (one Gumbel sample per candidate entry), ``merge_topk`` uses ``noise[b, 0]`` to pick one of the top-k
  candidates, ``merge`` and ``fifo`` use none of it. Every row is drawn whatever the strategy or
  warm-up state, so the noise stream does not depend on the data.

How the paper's ambiguities are resolved
----------------------------------------
* "Norm" in Norm(MLP(AvgPool(F_local))) is read as LayerNorm (learnable), the usual meaning in
  transformer-style papers; the cosine rule does not need unit-length entries.
* The MLP is Linear(C, C) - ReLU - Linear(C, D). AvgPool is the mean over the M keypoints.
* "When the number of stored entries exceeds L" is read as "once the buffer holds L entries": the
  L+1-th entry is the first one merged.
* Similarities are cosine similarities computed in float64 (ties are practically impossible, and a
  twin implementation in another library picks the same argmax); ties go to the lowest index.
* ``merge_topk`` picks uniformly among the k most similar entries (sorted by similarity, descending,
  ties by index) with index ``floor(u * k)``.
* FIFO overwrites the oldest entry; after warm-up the oldest is slot 0, so the pointer starts at 0.
* Gradients: the bank is a buffer and what is stored is always detached. Within one forward pass the
  rows written by this step's entries are differentiable functions of those entries
  (e.g. 0.5 * (old_row.detach() + entry)), and the read uses those rows, so the entry MLP and norm get
  gradients through the entries merged in the current step only.
* Read: single-head attention with D_k = D, projections without bias as written; the gate
  W_R, W_f in R^{C x 1} gives one scalar weight per keypoint, shared across channels.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor, nn

# GUMBEL_EPS keeps -log(-log(u)) finite in float64 for u drawn in float32; the NumPy twin uses the same.
from mempose.conventions import GUMBEL_EPS, MEMORY_MODES, MEMORY_STRATEGIES, MemoryMode, MemoryStrategy


def gumbel_from_uniform(noise: Tensor) -> Tensor:
    """Gumbel(0, 1) samples ``-log(-log(u))`` from uniform samples ``u`` in (0, 1), in float64."""
    u = noise.to(torch.float64).clamp(GUMBEL_EPS, 1.0 - GUMBEL_EPS)
    return -torch.log(-torch.log(u))


def cosine_to_rows(entry: Tensor, rows: Tensor) -> Tensor:
    """Cosine similarity (float64) between one entry (D,) and each of ``rows`` (L, D) -> (L,).

    Written as elementwise product and sum (no matmul) so that every row is reduced the same way.
    """
    entry64 = entry.to(torch.float64)
    rows64 = rows.to(torch.float64)
    dots = (rows64 * entry64).sum(-1)
    norms = torch.sqrt((rows64 * rows64).sum(-1)) * torch.sqrt((entry64 * entry64).sum())
    return dots / norms.clamp_min(1e-12)


def choose_update_slot(
    similarity: Tensor,
    noise_row: Tensor,
    strategy: MemoryStrategy,
    gumbel_scale: float,
    topk: int,
) -> int:
    """Index of the bank row a merge strategy updates. ``similarity`` (L,) float64, ``noise_row`` (L,)."""
    if strategy == "merge":
        scores = similarity
    elif strategy == "merge_gumbel":
        scores = similarity + gumbel_scale * gumbel_from_uniform(noise_row)
    elif strategy == "merge_topk":
        k = min(topk, similarity.numel())
        # Stable descending sort: ties keep the lower index first.
        order = torch.sort(similarity, descending=True, stable=True).indices[:k]
        pick = min(int(float(noise_row[0]) * k), k - 1)
        return int(order[pick])
    else:
        raise ValueError(f"not a merge strategy: {strategy!r}")
    return int(torch.argmax(scores))  # first maximum wins


class CategoryMemory(nn.Module):
    """Per-category memory buffer with MemPose's update rules, attention read and gated fusion.

    Args:
        num_categories: K, number of object categories.
        length: L, entries per category (the paper uses 96).
        feat_dim: C, width of F_local / F_global (256 in the paper).
        entry_dim: D, width of a memory entry (C in the paper).
        strategy: one of ``merge``, ``merge_gumbel`` (paper default), ``merge_topk``, ``fifo``.
        gumbel_scale: lambda of the Gumbel perturbation (0.1).
        topk: k of ``merge_topk``.
        init: ``warmup`` (paper: start empty, push until full) or ``random`` (the ablation "Random":
            buffers start full of random unit-scale entries, update and read active at once).
    """

    def __init__(
        self,
        num_categories: int = 6,
        length: int = 96,
        feat_dim: int = 256,
        entry_dim: int = 256,
        strategy: MemoryStrategy = "merge_gumbel",
        gumbel_scale: float = 0.1,
        topk: int = 4,
        init: Literal["warmup", "random"] = "warmup",
    ) -> None:
        super().__init__()
        if strategy not in MEMORY_STRATEGIES:
            raise ValueError(f"unknown memory strategy {strategy!r}; choose from {MEMORY_STRATEGIES}")
        if length < 1:
            raise ValueError("memory length must be >= 1 (use no memory module for length 0)")
        if init not in ("warmup", "random"):
            raise ValueError(f"unknown memory init {init!r}")
        self.num_categories = num_categories
        self.length = length
        self.feat_dim = feat_dim
        self.entry_dim = entry_dim
        self.strategy = strategy
        self.gumbel_scale = gumbel_scale
        self.topk = topk
        self.inference_mode: MemoryMode = "frozen"
        # Multi-process training sets this to a function (category, entries) -> (all categories,
        # all entries) that gathers every rank's batch in rank order, so that each rank applies the
        # same updates (with the same noise from an equally seeded generator) and banks stay equal.
        self.entry_gatherer: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None

        self.entry_mlp = nn.Sequential(
            nn.Linear(feat_dim, feat_dim), nn.ReLU(inplace=True), nn.Linear(feat_dim, entry_dim)
        )
        self.entry_norm = nn.LayerNorm(entry_dim)
        self.to_query = nn.Linear(feat_dim, entry_dim, bias=False)
        self.to_key = nn.Linear(entry_dim, entry_dim, bias=False)
        self.to_value = nn.Linear(entry_dim, feat_dim, bias=False)
        self.gate_read = nn.Linear(feat_dim, 1, bias=False)
        self.gate_global = nn.Linear(feat_dim, 1, bias=False)

        bank = torch.zeros(num_categories, length, entry_dim)
        fill = torch.zeros(num_categories, dtype=torch.int64)
        if init == "random":
            bank = torch.randn(num_categories, length, entry_dim)
            fill = torch.full((num_categories,), length, dtype=torch.int64)
        self.register_buffer("bank", bank)
        self.register_buffer("fill", fill)
        self.register_buffer("fifo_ptr", torch.zeros(num_categories, dtype=torch.int64))

    # ------------------------------------------------------------------ modes
    def set_inference_mode(self, mode: MemoryMode) -> None:
        """Memory behaviour in eval mode: ``frozen`` (paper default, buffers fixed) or ``update``.

        In training mode (``module.train()``) the memory always updates.
        """
        if mode not in MEMORY_MODES:
            raise ValueError(f"inference memory mode must be one of {MEMORY_MODES}, got {mode!r}")
        self.inference_mode = mode

    @property
    def updates_now(self) -> bool:
        """Whether a forward pass in the current mode changes the buffers."""
        return self.training or self.inference_mode == "update"

    # ------------------------------------------------------------------ entries
    def make_entry(self, kpt_feats: Tensor) -> Tensor:
        """Memory entry Norm(MLP(AvgPool(F_local))): (B, M, C) -> (B, D)."""
        return self.entry_norm(self.entry_mlp(kpt_feats.mean(dim=1)))

    def warm(self) -> Tensor:
        """(K,) bool: categories whose buffer is full (update and read are on)."""
        return self.fill >= self.length

    def new_noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """Uniform (B, L) noise in [0, 1) for one update call, from ``generator`` (CPU) if given."""
        return torch.rand(batch, self.length, generator=generator, dtype=torch.float32)

    # ------------------------------------------------------------------ update
    def update(
        self,
        category: Tensor,
        entries: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        write: bool = True,
    ) -> Tensor:
        """Apply the batch of entries in order and return the bank as seen by this step's read.

        Args:
            category: (B,) int64 category index of each entry.
            entries: (B, D) memory entries (may carry gradient).
            noise: (B, L) uniform samples in (0, 1); drawn from ``generator`` when None.
            write: store the result (detached) in the buffers.

        Returns:
            (K, L, D) bank whose rows written in this call depend differentiably on ``entries``.
        """
        if category.dim() != 1 or entries.dim() != 2 or entries.shape[0] != category.shape[0]:
            raise ValueError(f"expected category (B,) and entries (B, D), got {tuple(category.shape)}"
                             f" and {tuple(entries.shape)}")
        batch = entries.shape[0]
        if noise is None:
            noise = self.new_noise(batch, generator)
        if noise.shape != (batch, self.length):
            raise ValueError(f"noise must be (B, L) = ({batch}, {self.length}), got {tuple(noise.shape)}")
        noise = noise.detach().to(entries.device)

        live = self.bank.detach().clone().to(entries.dtype)
        fill = self.fill.detach().cpu().clone()
        ptr = self.fifo_ptr.detach().cpu().clone()
        cats = category.detach().cpu().tolist()
        for b, cat in enumerate(cats):
            if not 0 <= cat < self.num_categories:
                raise ValueError(f"category index {cat} outside [0, {self.num_categories})")
            entry = entries[b]
            if fill[cat] < self.length:  # warm-up: push into the next free slot
                slot = int(fill[cat])
                fill[cat] += 1
                new_row = entry
            elif self.strategy == "fifo":
                slot = int(ptr[cat])
                ptr[cat] = (slot + 1) % self.length
                new_row = entry
            else:
                similarity = cosine_to_rows(entry.detach(), live[cat].detach())
                slot = choose_update_slot(similarity, noise[b], self.strategy, self.gumbel_scale, self.topk)
                new_row = 0.5 * (live[cat, slot] + entry)
            index = (torch.tensor(cat, device=live.device), torch.tensor(slot, device=live.device))
            live = live.index_put(index, new_row)
        if write:
            with torch.no_grad():
                self.bank.copy_(live.detach().to(self.bank.dtype))
                self.fill.copy_(fill.to(self.fill.device))
                self.fifo_ptr.copy_(ptr.to(self.fifo_ptr.device))
        return live

    # ------------------------------------------------------------------ read
    def read(self, global_feats: Tensor, memory_rows: Tensor) -> Tensor:
        """Attention read over all L entries plus gated fusion (the ``memory_read`` seam).

        Args:
            global_feats: F_global (B, M, C), the GAFA output.
            memory_rows: (B, L, D), the bank rows of each object's category.

        Returns:
            F_aug (B, M, C) = w * F_R + (1 - w) * F_global with w = sigmoid(F_R W_R + F_global W_f),
            F_R = softmax(q k^T / sqrt(D)) v, q = F_global W_q, k = rows W_k, v = rows W_v.
        """
        query = self.to_query(global_feats)
        key = self.to_key(memory_rows)
        value = self.to_value(memory_rows)
        logits = torch.matmul(query, key.transpose(1, 2)) / math.sqrt(self.entry_dim)
        read_feats = torch.matmul(torch.softmax(logits, dim=-1), value)
        gate = torch.sigmoid(self.gate_read(read_feats) + self.gate_global(global_feats))
        return gate * read_feats + (1.0 - gate) * global_feats

    def forward(
        self,
        global_feats: Tensor,
        entries: Tensor,
        category: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The stateful step between the encoder and the pose head: update (if the mode says so), read.

        Args:
            global_feats: F_global (B, M, C). entries: (B, D) from :meth:`make_entry`.
            category: (B,) int64.

        Returns:
            F_aug (B, M, C); F_global itself for objects whose category is still warming up.
        """
        if self.updates_now:
            update_cats, update_entries = category, entries
            if self.entry_gatherer is not None:
                update_cats, update_entries = self.entry_gatherer(category, entries)
            bank = self.update(update_cats, update_entries, noise=noise, generator=generator, write=True)
        else:
            bank = self.bank
        warm = self.fill >= self.length
        fused = self.read(global_feats, bank[category].to(global_feats.dtype))
        return torch.where(warm[category].view(-1, 1, 1), fused, global_feats)
