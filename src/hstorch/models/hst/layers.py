"""The Transformer layer of Figure 3 (top right): multi-head attention, dense layers and post-LayerNorm."""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial

import torch
import torch.nn.functional as F
from torch import nn


def safe_key_mask(mask: torch.Tensor) -> torch.Tensor:
    """A boolean attention mask (True = attend) where a query with no valid key attends to every key.

    Such queries belong to padding agents; their (finite) outputs are never used, and without this
    the softmax over an empty set gives NaN.
    """
    return mask | ~mask.any(-1, keepdim=True)


def attention_mask(mask: torch.Tensor) -> torch.Tensor:
    """``[N, 1|L, S]`` -> the safe ``[N, 1, 1|L, S]`` mask SDPA takes (one head axis; a key-only mask stays
    unexpanded along the queries)."""
    return safe_key_mask(mask).unsqueeze(1)


class Dropout(nn.Module):
    """Inverted dropout drawing one random byte per element: ``p`` is rounded to a multiple of 1/256.

    The same job as :class:`torch.nn.Dropout`, about four times faster on a CPU, where the Bernoulli
    sampler draws a full random word per element (the largest single cost of a training step before).
    The bytes come from torch's default generator, so ``torch.manual_seed`` and RNG-state checkpoints
    cover them.
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.threshold = round(p * 256)  # a byte below this is dropped
        self.p = self.threshold / 256

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.threshold == 0:
            return x
        n = x.numel()
        # every bit random: the default random_() range leaves the top bit of each word 0
        words = torch.empty((n + 7) // 8, dtype=torch.int64, device=x.device).random_(-2 ** 63, 2 ** 63 - 1)
        keep = words.view(torch.uint8)[:n].view(x.shape) >= self.threshold
        return x * keep * (1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


def few_key_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, dropout_p: float = 0.0) -> torch.Tensor:
    """Softmax attention of ``q [N, heads, L, d]`` over a few keys ``k, v [N, heads, S, d]`` (no mask), for the
    mode attention, whose keys are the handful of modes. The CPU flash kernel sets up every (sequence, head)
    pair for a few dozen multiply-adds, so this computes it as a softmax between two batched matmuls
    (docs/performance.md, "Mode attention off the flash kernel"); under a compiler (``torch.compile``,
    ``torch.export``: the AOTInductor package) with at most 8 keys as a broadcast multiply-and-sum instead,
    which Inductor fuses into a few elementwise kernels. Dropout on the attention weights keeps the flash
    kernel, and the ONNX export turns the forms off (``MultiHeadAttention.few_key_forms``)."""
    if dropout_p:
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p)
    scale = q.shape[-1] ** -0.5
    if k.shape[-2] <= 8 and (torch.compiler.is_compiling() or torch.compiler.is_exporting()):
        s = (q.unsqueeze(-2) * (k * scale).unsqueeze(-3)).sum(-1)  # [N, heads, L, S]
        return (torch.softmax(s, -1).unsqueeze(-1) * v.unsqueeze(-3)).sum(-2)  # [N, heads, L, d]
    return torch.softmax((q * scale) @ k.transpose(-1, -2), -1) @ v


class BakedLinear(nn.Module):
    """``x @ W.T + b`` for inference builds, with ``W`` stored transposed (``[in, out]``, contiguous) as a
    buffer: the matrix library then multiplies two row-major operands, which costs fewer microseconds per
    call with a few rows (docs/performance.md), and the bias add is left for a compiler to fuse into what
    follows. No parameters: a baked model is for inference only (:meth:`HumanSceneTransformer.baked`)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None) -> None:
        super().__init__()
        self.out_features, self.in_features = weight.shape
        self.register_buffer("weight_t", weight.detach().t().contiguous())
        self.register_buffer("bias", None if bias is None else bias.detach().clone())

    @classmethod
    def from_linear(cls, layer: nn.Linear) -> BakedLinear:
        return cls(layer.weight, layer.bias)

    @property
    def weight(self) -> torch.Tensor:
        """``[out, in]``, as :class:`torch.nn.Linear` has it (a view)."""
        return self.weight_t.t()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.matmul(x, self.weight_t)
        return y if self.bias is None else y + self.bias

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, bias={self.bias is not None}"


class MultiHeadAttention(nn.Module):
    fuse_for_inference = True
    """Class switch: stack the q, k, v matmuls when autograd is off (benchmarks turn it off to compare)."""
    fold_learned_queries = True
    """Class switch: :meth:`learned_query` in the key space (benchmarks turn it off to compare)."""
    few_key_forms = True
    """Class switch: :func:`few_key_attention` for layers made with ``few_keys`` (benchmarks turn it off)."""

    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float, kv_dim: int | None = None,
                 few_keys: bool = False) -> None:
        super().__init__()
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        self.few_keys = few_keys  # the keys are a few modes: few_key_attention, not the flash kernel
        kv_dim = kv_dim or dim
        self.q = nn.Linear(dim, heads * head_dim)
        self.k = nn.Linear(kv_dim, heads * head_dim)
        self.v = nn.Linear(kv_dim, heads * head_dim)
        self.out = nn.Linear(heads * head_dim, dim)
        self._fused: tuple | None = None  # (versions, the stacked weights) for inference
        self._folded: tuple | None = None  # (versions, the folded weights of learned_query) for inference
        # set by bake(): the stacked and folded projections as fixed layers, for inference builds
        self.baked_qkv: BakedLinear | None = None
        self.baked_kv: BakedLinear | None = None
        self.baked_ov: BakedLinear | None = None
        self.baked_scores: BakedLinear | None = None
        self.baked_mean: BakedLinear | None = None

    @classmethod
    @contextmanager
    def flash_for_modes(cls) -> Iterator[None]:
        """Within this block every layer takes the flash kernel, the mode attention too (``few_key_forms`` off,
        then back as it was): for exports whose runtime runs the flash graph faster, and for benchmarks."""
        before = cls.few_key_forms
        cls.few_key_forms = False
        try:
            yield
        finally:
            cls.few_key_forms = before

    def bake(self, query: torch.Tensor | None = None) -> None:
        """Fix the inference-time projections as :class:`BakedLinear` layers, so that an export holds them
        as constants instead of rebuilding them on every call: q, k, v stacked (and k, v), the value and
        output projections of one key multiplied into one layer, and with ``query`` (a learned query,
        ``[L, d]``) the folded weights of :meth:`learned_query`. For a copy that only infers
        (:meth:`HumanSceneTransformer.baked`): later changes to the parameters are not seen."""
        if not isinstance(self.q.weight, torch.Tensor):  # quantised layers: nothing to stack
            return
        dtype = self.q.weight.dtype
        f32 = copy.deepcopy(self).float()  # products in float32, rounded once to the weights' type

        def baked(w: torch.Tensor, b: torch.Tensor) -> BakedLinear:
            return BakedLinear(w.to(dtype), b.to(dtype))

        with torch.no_grad():
            D = self.heads * self.head_dim
            q, k, v, out = f32.q, f32.k, f32.v, f32.out
            if q.in_features == k.in_features:  # self-attention is possible: stack q, k, v
                w, b = torch.cat([q.weight, k.weight, v.weight]), torch.cat([q.bias, k.bias, v.bias])
                self.baked_qkv, self.baked_kv = baked(w, b), baked(w[D:], b[D:])
            self.baked_ov = baked(out.weight @ v.weight, out.weight @ v.bias + out.bias)
            if query is not None:
                u, u_b, w_ov, b_ov = f32.folded_weights(query.float())
                self.baked_scores, self.baked_mean = baked(u, u_b), baked(w_ov, b_ov)

    def _params_key(self, extra: tuple[torch.Tensor, ...] = ()) -> tuple:
        """Changes whenever a projection parameter (or one of ``extra``) is modified or moved."""
        params = (*extra, self.q.weight, self.q.bias, self.k.weight, self.k.bias, self.v.weight, self.v.bias,
                  self.out.weight, self.out.bias)
        return tuple((p._version, p.data_ptr()) for p in params)

    def folded_weights(self, query: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """For a query that does not depend on the input (``[L, d]``, learned), fold the projections:

        * ``u [L*heads, c]`` and ``u_b [L*heads]``: head h's scaled query moved through the key projection,
          so the scores are ``kv @ u.T + u_b`` (``u_b``, from the key bias, is the same for every key and
          cancels in the softmax; it is kept so that every parameter takes part in the graph);
        * ``w_ov [dim, heads*c]`` and ``b_ov [dim]``: each head's value projection followed by its slice
          of the output projection, applied to the attention-weighted mean of the raw keys (the weights
          sum to one, so the value bias becomes a constant).
        """
        H, hd = self.heads, self.head_dim
        qh = self.q(query).view(-1, H, hd) * hd ** -0.5  # [L, H, hd]
        u = torch.einsum("lhe,hec->lhc", qh, self.k.weight.view(H, hd, -1)).flatten(0, 1)  # [L*H, c]
        u_b = (qh * self.k.bias.view(H, hd)).sum(-1).flatten()  # [L*H]
        w_ov = torch.einsum("dhe,hec->dhc", self.out.weight.view(-1, H, hd),
                            self.v.weight.view(H, hd, -1)).flatten(1)  # [dim, H*c]
        b_ov = self.out.weight @ self.v.bias + self.out.bias  # [dim]
        return u, u_b, w_ov, b_ov

    def learned_query(self, query: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """Attention of a learned query ``[L, d]`` (the same for all N) over ``kv [N, S, c]``; mask
        broadcastable to ``[N, L, S]`` (True = attend). Equal to ``forward(query.expand(N, L, d), kv, mask)``
        but computed in the key space: no key or value projection of the S keys, which is most of the
        work when heads * head_dim is larger than c (the feature attention's heads are as wide as the
        model). Quantised layers take the plain path."""
        N, S, c = kv.shape
        L = query.shape[0]
        if not isinstance(self.q.weight, torch.Tensor) or not self.fold_learned_queries:
            return self(query.expand(N, L, query.shape[-1]), kv, mask)
        H = self.heads
        score_layer, mean_layer = self.folded_layers(query)
        scores = score_layer(kv).view(N, S, L, H).permute(0, 3, 2, 1)  # [N, H, L, S]
        if mask is not None:
            keep = safe_key_mask(mask.expand(N, L, S)).unsqueeze(1)  # [N, 1, L, S]
            scores = scores.masked_fill(~keep, float("-inf"))
        p = torch.softmax(scores, -1)
        if self.training and self.dropout > 0:
            p = F.dropout(p, self.dropout)
        mean_kv = (p.reshape(N, H * L, S) @ kv).view(N, H, L, c)  # [N, H, L, c] per head, the weighted keys
        return mean_layer(mean_kv.transpose(1, 2).reshape(N, L, H * c))  # [N, L, dim]

    def folded_layers(self, query: torch.Tensor) -> tuple[Callable[[torch.Tensor], torch.Tensor], ...]:
        """:meth:`learned_query`'s two maps, key tokens -> scores and weighted keys -> output: the baked
        layers, or the folded weights (built in the graph with autograd or while tracing, else cached)."""
        if self.baked_scores is not None and self.baked_mean is not None and not self.training:
            return self.baked_scores, self.baked_mean
        if (torch.is_grad_enabled() or torch.jit.is_tracing() or torch.compiler.is_compiling()
                or torch.compiler.is_exporting()):
            u, u_b, w_ov, b_ov = self.folded_weights(query)  # in the graph
        else:
            key = self._params_key((query,))
            if self._folded is None or self._folded[0] != key:
                with torch.no_grad():
                    self._folded = (key, *self.folded_weights(query))
            u, u_b, w_ov, b_ov = self._folded[1:]
        return partial(F.linear, weight=u, bias=u_b), partial(F.linear, weight=w_ov, bias=b_ov)

    def fused_layers(self) -> tuple[Callable[[torch.Tensor], torch.Tensor], ...]:
        """The stacked q-k-v and k-v maps of inference (:meth:`fused_qkv`), or the baked layers."""
        if self.baked_qkv is not None and self.baked_kv is not None:
            return self.baked_qkv, self.baked_kv
        w, b, w_kv, b_kv = self.fused_qkv()
        return partial(F.linear, weight=w, bias=b), partial(F.linear, weight=w_kv, bias=b_kv)

    def fused_qkv(self) -> tuple[torch.Tensor, ...]:
        """The q, k and v projections stacked for inference: ``[3D, d]`` weight and ``[3D]`` bias (self-attention:
        one matmul instead of three), and their k-v rows ``[2D, d]``, ``[2D]`` (cross-attention: two instead
        of three). Rebuilt whenever a parameter changes."""
        params = (self.q.weight, self.q.bias, self.k.weight, self.k.bias, self.v.weight, self.v.bias)
        D = self.heads * self.head_dim
        if torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.compiler.is_exporting():
            w, b = torch.cat(params[0::2]), torch.cat(params[1::2])  # in the graph; frozen exports fold it
            return w, b, w[D:], b[D:]
        key = self._params_key()
        if self._fused is None or self._fused[0] != key:
            with torch.no_grad():
                w, b = torch.cat(params[0::2]), torch.cat(params[1::2])
                self._fused = (key, w, b, w[D:], b[D:])
        return self._fused[1:]

    def forward(self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """q ``[N, L, d]``, kv ``[N, S, d]``, mask broadcastable to ``[N, L, S]`` (True = attend), or one
        already made safe and shaped ``[N, 1, 1|L, S]`` (:func:`attention_mask`, for masks built once)."""
        N, L, _ = q.shape
        S = kv.shape[1]
        D = self.heads * self.head_dim
        if S == 1 and not self.training:  # one key (a 1-mode model's mode attention): every weight is 1
            y = self.baked_ov(kv) if self.baked_ov is not None else self.out(self.v(kv))  # [N, 1, dim]
            return y if L == 1 else y.expand(N, L, y.shape[-1])
        if (torch.is_grad_enabled() or not self.fuse_for_inference or q.shape[-1] != kv.shape[-1]
                or not isinstance(self.q.weight, torch.Tensor)):  # the layers as they are (also: quantised)
            qh = self.q(q).view(N, L, self.heads, self.head_dim).transpose(1, 2)  # [N, heads, L, hd]
            kh = self.k(kv).view(N, S, self.heads, self.head_dim).transpose(1, 2)
            vh = self.v(kv).view(N, S, self.heads, self.head_dim).transpose(1, 2)
        else:  # inference: one matmul for q, k, v (self-attention) or for k, v (cross-attention)
            qkv_layer, kv_layer = self.fused_layers()
            if kv is q:
                qkv = qkv_layer(q).view(N, L, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
                qh, kh, vh = qkv.unbind(0)  # [N, heads, L, hd] each
            else:
                qh = self.q(q).view(N, L, self.heads, self.head_dim).transpose(1, 2)
                kvh = kv_layer(kv).view(N, S, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
                kh, vh = kvh.unbind(0)
        dropout_p = self.dropout if self.training else 0.0
        if self.few_keys and self.few_key_forms and mask is None:
            y = few_key_attention(qh, kh, vh, dropout_p)  # [N, heads, L, hd]
        else:
            if mask is not None and mask.dim() == 3:
                mask = attention_mask(mask.expand(N, mask.shape[-2], S))
            y = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=mask, dropout_p=dropout_p)
        return self.out(y.transpose(1, 2).reshape(N, L, D))


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, ff: int, out: int | None = None) -> None:
        super().__init__(nn.Linear(dim, ff), nn.ReLU(), nn.Linear(ff, out or dim))


class TransformerLayer(nn.Module):
    """Post-LN Transformer layer: ``x = LN(q + MHA(q, kv)); x = LN(x + FF(x))``, dropout on both branches;
    with ``norm_first``, pre-LN: ``x = q + MHA(LN(q), LN(kv)); x = x + FF(LN(x))``.

    Self-attention (SA) when ``kv`` is ``q``; cross-attention (XA) otherwise.
    """

    dense_rows = True
    """Class switch: make strided inputs contiguous first (benchmarks turn it off to compare)."""

    def __init__(self, dim: int, ff: int, heads: int, head_dim: int, dropout: float,
                 kv_dim: int | None = None, attn_dropout: float | None = None, few_keys: bool = False,
                 norm_first: bool = False) -> None:
        super().__init__()
        if norm_first and kv_dim not in (None, dim):
            raise ValueError("a pre-LN layer normalises its keys with its queries' LayerNorm: kv_dim must be dim")
        self.norm_first = norm_first
        self.attn = MultiHeadAttention(dim, heads, head_dim, dropout if attn_dropout is None else attn_dropout, kv_dim,
                                       few_keys=few_keys)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ff = FeedForward(dim, ff)
        self.drop = Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        # Dense rows for the linear layers: with one scene, the stack's permuted views ([M, A*T] of
        # [A, T, M] tokens) stay strided, and a linear layer on a strided 3-D input becomes a batched matmul
        # over a broadcast weight (in bfloat16 it copies the weight per row; docs/performance.md).
        if not self.dense_rows:
            kv = q if kv is None else kv
        elif kv is None or kv is q:  # self-attention
            q = kv = q.contiguous()
        else:
            q, kv = q.contiguous(), kv.contiguous()
        if self.norm_first:
            qn = self.norm1(q)
            x = q + self.drop(self.attn(qn, qn if kv is q else self.norm1(kv), mask))
            return x + self.drop(self.ff(self.norm2(x)))
        x = self.norm1(q + self.drop(self.attn(q, kv, mask)))
        return self.norm2(x + self.drop(self.ff(x)))
