"""Label-oracle extractor: ground-truth instance masks as regions, a sentence encoder for CLIP, plus ambiguity.

This is the offline default (docs/design.md, "Running without a GPU"): it needs a source that carries
``Frame.instance_mask`` and ``Frame.class_mask`` and a ``class_names`` list (index = class id, id 0 = none).

Regions are the ground-truth instances of the frame. Each region's embedding starts from the all-MiniLM-L6-v2
embedding of ``prompt.format(class_name)`` and then gets CLIP-like ambiguity added on purpose (all seeded and
documented in :class:`OracleConfig`), so that a single fixed similarity threshold is *not* enough:

1. *atypicality*: every instance has a fixed random offset direction (seeded by ``seed`` and the instance id),
   orthogonal to its class embedding, with a strength that depends on the class (seeded by ``seed`` and the class
   id) and on the instance; this moves the cosine between an instance and its own class text to
   ``1 / sqrt(1 + a^2)`` and makes the spread class-dependent (what CLIP does with atypical objects).
2. *class confusion*: every class is pulled towards its semantically nearest other class (nearest class-name
   embedding) with a class-dependent weight (seeded by ``seed`` and the class id), as CLIP confuses a stool with a
   chair or a cabinet with a bookshelf; this makes the best threshold differ from class to class.
3. *context mixing*: per view, a region's embedding is mixed with the embeddings of the instances whose masks touch
   it in this view, weighted by the length of the shared boundary (CLIP crops see their surroundings).
4. *view noise*: per view, an isotropic random vector is added.
5. *boundary bleed*: regions are dilated a few pixels into neighbouring regions (random order and radius per view),
   so region borders are wrong as SAM's are.

Confidences are 1.0 minus penalties for small and image-truncated regions. Everything is deterministic per
``(seed, frame.index)``. The query side (:attr:`OracleExtractor.text_encoder`) is the same MiniLM encoder with the
same prompt and knows nothing about the scene.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from opengs_fusion.datasets.base import Frame
from opengs_fusion.semantics.base import RegionSet, TextEncoder, l2_normalize
from opengs_fusion.semantics.minilm import DEFAULT_PROMPT, MiniLMTextEncoder

_TAG_INSTANCE = 1
_TAG_CLASS = 2
_TAG_VIEW = 3


@dataclasses.dataclass
class OracleConfig:
    """Ambiguity knobs of the label oracle (all assumptions: the paper's pipeline uses real SAM + CLIP).

    Defaults are chosen so that the similarity of a fused voxel to its own class text varies with a
    class-dependent spread, and neighbouring / semantically close classes score high too, which leaves a clear gap
    between the best single global threshold and per-class best thresholds (what adaptive thresholding exploits;
    measured on the real 3D map, docs/decisions.md "Semantics"). Set every strength to 0 (``OracleConfig.exact()``)
    for clean ground-truth embeddings.

    Attributes:
        seed: master seed; instance offsets use ``(seed, instance_id)``, class spread ``(seed, class_id)`` and the
            per-view terms ``(seed, frame.index)``.
        prompt: template applied to the class name (and, by the text encoder, to queries). Default
            ``"a photo of a {}"``.
        atypicality: base norm ``a`` of the per-instance offset relative to the unit class embedding (cosine to the
            own class text = 1 / sqrt(1 + a^2)). Default 0.4 (measured, docs/decisions.md).
        class_spread: per-class multiplier on ``atypicality`` drawn in ``[1 - s, 1 + s]``. Default 0.6 (0.9 narrowed
            the threshold gap).
        instance_spread: per-instance multiplier drawn uniformly in ``[1 - s, 1 + s]`` (clipped at 0). Default 0.8
            (measured: widens each class's own distribution).
        confusion: maximum weight of the nearest other class's embedding mixed into a class (drawn in
            ``[0, confusion]`` per class). Default 0.5 (measured: up to 0.5 every class stays closer to its own
            text than to its confuser).
        context_mix: mean weight of the neighbour embeddings in a region's embedding (0 = none). Default 0.45
            (measured; at 0.5 a bin on the floor ranks "floor" first in most views).
        context_jitter: per-view, per-region relative jitter of ``context_mix`` (uniform in ``[1 - j, 1 + j]``).
            Default 0.5.
        adjacency_px: masks closer than this many pixels (horizontally/vertically) count as touching. Default 2.
        view_noise: norm of the per-view isotropic noise vector added before normalisation. Default 0.15 (measured).
        bleed_px: maximum dilation (pixels) of a region into its neighbours per view; the radius is drawn in
            ``[0, bleed_px]`` per region and view. Default 3.
        small_region_frac: regions smaller than this fraction of the image get a lower confidence. Default 0.005.
        small_penalty: confidence penalty at zero area, decreasing linearly to 0 at ``small_region_frac``.
            Default 0.5.
        truncation_penalty: confidence penalty for regions touching the image border. Default 0.2.
        min_confidence: lower clip of the confidence (confidences stay in (0, 1]). Default 0.05.
        stratified: draw the per-class atypicality and confusion weights by stratified sampling over the classes
            of the room (see :meth:`OracleExtractor._class_quantile`) rather than independently. Default True.
    """

    seed: int = 0
    prompt: str = DEFAULT_PROMPT
    atypicality: float = 0.4
    class_spread: float = 0.6
    instance_spread: float = 0.8
    confusion: float = 0.5
    context_mix: float = 0.45
    context_jitter: float = 0.5
    adjacency_px: int = 2
    view_noise: float = 0.15
    bleed_px: int = 3
    small_region_frac: float = 0.005
    small_penalty: float = 0.5
    truncation_penalty: float = 0.2
    min_confidence: float = 0.05
    stratified: bool = True

    def __post_init__(self) -> None:
        for name in ("atypicality", "instance_spread", "confusion", "context_mix", "context_jitter", "view_noise",
                     "small_region_frac", "small_penalty", "truncation_penalty"):
            if getattr(self, name) < 0:
                raise ValueError(f"OracleConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.class_spread <= 1:
            raise ValueError(f"OracleConfig.class_spread must be in [0, 1], got {self.class_spread}")
        if self.context_mix > 1 or self.confusion > 1:
            raise ValueError("OracleConfig.context_mix and confusion must be <= 1")
        if self.adjacency_px < 1 or self.bleed_px < 0:
            raise ValueError("OracleConfig.adjacency_px must be >= 1 and bleed_px >= 0")
        if not 0 < self.min_confidence <= 1:
            raise ValueError(f"OracleConfig.min_confidence must be in (0, 1], got {self.min_confidence}")
        if "{}" not in self.prompt:
            raise ValueError(f"OracleConfig.prompt must contain '{{}}', got {self.prompt!r}")

    @classmethod
    def exact(cls, seed: int = 0) -> OracleConfig:
        """No ambiguity at all: region = instance, embedding = class-prompt embedding, confidence 1."""
        return cls(seed=seed, atypicality=0.0, instance_spread=0.0, confusion=0.0, context_mix=0.0, view_noise=0.0,
                   bleed_px=0, small_penalty=0.0, truncation_penalty=0.0)


def instance_regions(instance_mask: np.ndarray, class_mask: np.ndarray, num_classes: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relabel ground-truth instances as regions 1..K.

    Args:
        instance_mask: int [H, W] instance ids, 0 = none.
        class_mask: int [H, W] class ids, 0 = none, < num_classes.
        num_classes: len(class_names).
    Returns:
        (label_map int32 [H, W] with 0 = none, instance_ids int64 [K], class_ids int64 [K] = majority class).
    """
    inst = np.asarray(instance_mask)
    cls = np.asarray(class_mask).astype(np.int64)
    if cls.size and (cls.min() < 0 or cls.max() >= num_classes):
        raise ValueError(f"class_mask: class id {int(cls.max())} out of range for {num_classes} class names")
    valid = (inst > 0) & (cls > 0)
    ids, inverse = np.unique(inst[valid], return_inverse=True)
    label = np.zeros(inst.shape, dtype=np.int32)
    label[valid] = inverse.astype(np.int32) + 1
    k = len(ids)
    counts = np.bincount(inverse * num_classes + cls[valid], minlength=k * num_classes).reshape(k, num_classes)
    return label, ids.astype(np.int64), counts.argmax(axis=1).astype(np.int64)


def shared_boundary(label_map: np.ndarray, num_regions: int, max_px: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Shared-boundary lengths between regions.

    Args:
        label_map: int32 [H, W], 0 = none, 1..K regions.
        num_regions: K.
        max_px: pixel pairs up to this horizontal/vertical distance count as touching.
    Returns:
        (adjacency float64 [K, K] symmetric, zero diagonal: number of touching pixel pairs,
         boundary float64 [K]: number of pixel pairs between the region and anything else, including no region).
    """
    k = num_regions
    adj = np.zeros((k + 1) * (k + 1), dtype=np.float64)
    for d in range(1, max_px + 1):
        for a, b in ((label_map[:, :-d], label_map[:, d:]), (label_map[:-d, :], label_map[d:, :])):
            diff = a != b
            adj += np.bincount(a[diff].astype(np.int64) * (k + 1) + b[diff], minlength=(k + 1) ** 2)
    adj = adj.reshape(k + 1, k + 1)
    adj = adj + adj.T
    boundary = adj[1:, :].sum(axis=1)
    return adj[1:, 1:], boundary


def bleed_regions(label_map: np.ndarray, radii: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Dilate regions into their labelled neighbours (never into "no region" pixels).

    Args:
        label_map: int32 [H, W], 0 = none.
        radii: int [K] dilation radius per region (pixels, city-block).
        order: int [K] permutation of 0..K-1; later regions overwrite earlier ones.
    Returns:
        int32 [H, W] new label map.
    """
    out = label_map.copy()
    h, w = label_map.shape
    for k in order:
        r = int(radii[k])
        if r <= 0:
            continue
        vv, uu = np.nonzero(label_map == k + 1)
        if vv.size == 0:
            continue
        v0, v1 = max(vv.min() - r, 0), min(vv.max() + r + 1, h)
        u0, u1 = max(uu.min() - r, 0), min(uu.max() + r + 1, w)
        sub = label_map[v0:v1, u0:u1] == k + 1
        grown = ndimage.binary_dilation(sub, iterations=r)
        target = out[v0:v1, u0:u1]
        paint = grown & (label_map[v0:v1, u0:u1] > 0)
        target[paint] = k + 1
    return out


class OracleExtractor:
    """Ground-truth instances + MiniLM class-prompt embeddings with seeded CLIP-like ambiguity.

    Args:
        class_names: names indexed by class id (index 0 = none/background, never embedded).
        config: ambiguity settings (default :class:`OracleConfig`).
        text_encoder: query-side encoder of the same family; default a :class:`MiniLMTextEncoder` with
            ``config.prompt``. Region embeddings are ``text_encoder.encode_text([class_name])`` plus ambiguity.
    """

    def __init__(self, class_names: Sequence[str], config: OracleConfig | None = None,
                 text_encoder: TextEncoder | None = None) -> None:
        if len(class_names) < 2:
            raise ValueError("class_names needs index 0 (none) plus at least one class")
        self.class_names = list(class_names)
        self.config = config or OracleConfig()
        self._text = text_encoder if text_encoder is not None else MiniLMTextEncoder(self.config.prompt)
        self.dim = int(self._text.dim)
        self._class_emb: np.ndarray | None = None
        self._instance_emb: dict[tuple[int, int], np.ndarray] = {}

    @property
    def text_encoder(self) -> TextEncoder:
        return self._text

    def class_embeddings(self) -> np.ndarray:
        """float32 [C, D] prompt embeddings of all class names (row 0 included; cached)."""
        if self._class_emb is None:
            self._class_emb = self._text.encode_text([n if n else "nothing" for n in self.class_names])
        return self._class_emb

    def _class_quantile(self, class_id: int, stream: int) -> float:
        """A per-class draw in [0, 1) (deterministic per ``(seed, class_id, stream)``).

        With ``config.stratified`` the classes of one seed share one random permutation of the strata
        ``[r / C, (r + 1) / C)`` (C = number of classes) and each class draws uniformly inside its stratum, so every
        room gets the whole range (some clean classes, some strongly confused ones) instead of whatever C
        independent draws give; without it the draw is plain uniform.
        """
        rng = np.random.default_rng([self.config.seed, _TAG_CLASS, int(class_id), stream])
        u = float(rng.uniform())
        if not self.config.stratified:
            return u
        n = max(len(self.class_names) - 1, 1)
        rank = np.random.default_rng([self.config.seed, _TAG_CLASS, 0, stream]).permutation(n)
        return float((rank[(int(class_id) - 1) % n] + u) / n)

    def class_atypicality(self, class_id: int) -> float:
        """Offset norm multiplier of a class (deterministic per ``(seed, class_id)``)."""
        s = self.config.class_spread
        return float(self.config.atypicality * (1.0 - s + 2.0 * s * self._class_quantile(class_id, 0)))

    def class_confuser(self, class_id: int) -> tuple[int, float]:
        """(nearest other class id by class-name embedding, mixing weight in [0, confusion]) of a class."""
        emb = self.class_embeddings()
        sims = emb[1:] @ emb[class_id]
        sims[class_id - 1] = -np.inf
        other = int(np.argmax(sims)) + 1 if len(sims) > 1 else class_id
        return other, float(self.config.confusion * self._class_quantile(class_id, 1))

    def instance_embedding(self, instance_id: int, class_id: int) -> np.ndarray:
        """float32 [D] unit embedding of an instance: class embedding + its fixed atypicality offset (cached)."""
        key = (int(instance_id), int(class_id))
        e = self._instance_emb.get(key)
        if e is None:
            other, wc = self.class_confuser(class_id) if class_id > 0 else (class_id, 0.0)
            base = l2_normalize((1.0 - wc) * self.class_embeddings()[class_id] + wc * self.class_embeddings()[other])
            rng = np.random.default_rng([self.config.seed, _TAG_INSTANCE, int(instance_id)])
            u = rng.standard_normal(self.dim)
            u -= (u @ base) * base
            u /= max(float(np.linalg.norm(u)), 1e-12)
            si = self.config.instance_spread
            a = self.class_atypicality(class_id) * rng.uniform(max(1.0 - si, 0.0), 1.0 + si)
            e = l2_normalize(base + a * u)
            self._instance_emb[key] = e
        return e

    def extract(self, frame: Frame) -> RegionSet:
        """Regions of one frame.

        Args:
            frame: must carry ``instance_mask`` and ``class_mask`` (int [H, W]).
        Returns:
            RegionSet: label_map int32 [H, W] (bled instances), embeddings float16 [K, D] (unit rows),
            confidences float32 [K] in (0, 1].
        """
        if frame.instance_mask is None or frame.class_mask is None:
            raise ValueError(
                f"OracleExtractor: frame {frame.index} has no instance_mask/class_mask; the label oracle needs a "
                "source with ground-truth instance masks (use --extractor onnx/open_clip for other data)"
            )
        cfg = self.config
        label0, ids, cls = instance_regions(frame.instance_mask, frame.class_mask, len(self.class_names))
        k = len(ids)
        h, w = label0.shape
        if k == 0:
            return RegionSet(label0, np.zeros((0, self.dim), np.float16), np.zeros((0,), np.float32))
        rng = np.random.default_rng([cfg.seed, _TAG_VIEW, int(frame.index)])
        inst = np.stack([self.instance_embedding(i, c) for i, c in zip(ids, cls)])  # [K, D]

        # context mixing with touching instances, weighted by shared boundary
        adj, _ = shared_boundary(label0, k, cfg.adjacency_px)
        wsum = adj.sum(axis=1, keepdims=True)
        neigh = np.where(wsum > 0, (adj @ inst) / np.maximum(wsum, 1e-12), inst)
        j = cfg.context_jitter
        mix = np.clip(cfg.context_mix * rng.uniform(1.0 - j, 1.0 + j, size=(k, 1)), 0.0, 1.0)
        mix = np.where(wsum > 0, mix, 0.0)
        emb = (1.0 - mix) * inst + mix * neigh
        # per-view noise of norm ~view_noise
        emb = emb + cfg.view_noise * rng.standard_normal((k, self.dim)) / np.sqrt(self.dim)
        emb = l2_normalize(emb)

        # boundary bleed
        radii = rng.integers(0, cfg.bleed_px + 1, size=k)
        order = rng.permutation(k)
        label = bleed_regions(label0, radii, order) if cfg.bleed_px > 0 else label0

        # confidences
        area = np.bincount(label.ravel(), minlength=k + 1)[1:].astype(np.float64)
        small_px = max(cfg.small_region_frac * h * w, 1.0)
        small = np.clip(1.0 - area / small_px, 0.0, 1.0)
        border = np.concatenate([label0[0], label0[-1], label0[:, 0], label0[:, -1]])
        truncated = np.zeros(k + 1, dtype=bool)
        truncated[border] = True
        conf = 1.0 - cfg.small_penalty * small - cfg.truncation_penalty * truncated[1:]
        conf = np.clip(conf, cfg.min_confidence, 1.0).astype(np.float32)
        rs = RegionSet(label.astype(np.int32), emb.astype(np.float16), conf)
        rs.validate()
        return rs
