"""Convolutions as matrix products: the same layers as ``nn.Conv`` / ``nn.ConvTranspose``.

Why. The update is compute-bound in the decoder's deconvolutions, and training K seeds in one
program means ``jax.vmap`` over per-seed weights. XLA lowers a vmapped convolution with batched
*weights* to a grouped convolution (``feature_group_count=K``), which ran slower in total than
one seed alone on an H100 (shared/notes/measured.md: 8 seeds gave 480 updates/s vs 720 for one).
A matrix product with batched weights is a batched GEMM, which vmaps for free. So here

  conv:            patches (k*k strided slices of the input, no weights involved) @ kernel
  conv-transpose:  input @ kernel (every input pixel -> its k x k output taps), then the taps
                   are overlap-added into the output (pads and adds, no weights involved)

Both do exactly the FLOPs of the direct form (no zero taps) and read the parameters of the Flax
layers they replace ({'kernel': [kh, kw, cin, cout], 'bias': [cout]}, the same initialisers), so
``network.conv_impl`` can be switched on an existing checkpoint; tests/test_layers.py checks
outputs and gradients against ``nn.Conv`` / ``nn.ConvTranspose``.
"""

from __future__ import annotations

from typing import Any, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

CONV_IMPLS = ("xla", "matmul")


def _same_pads(size: int, k: int, s: int) -> Tuple[int, int]:
  """XLA's 'SAME' padding of one axis (lax.padtype_to_pads): output ceil(size / s)."""
  out = -(-size // s)
  total = max((out - 1) * s + k - size, 0)
  return total // 2, total - total // 2


def conv2d(x: jax.Array, kernel: jax.Array, strides: Tuple[int, int], padding: str) -> jax.Array:
  """NHWC cross-correlation, as ``lax.conv_general_dilated`` (no dilation), via one GEMM."""
  kh, kw, cin, cout = kernel.shape
  sh, sw = strides
  if padding == "SAME":
    ph, pw = _same_pads(x.shape[1], kh, sh), _same_pads(x.shape[2], kw, sw)
    x = jnp.pad(x, ((0, 0), ph, pw, (0, 0)))
  elif padding != "VALID":
    raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")
  b, h, w, _ = x.shape
  ho, wo = (h - kh) // sh + 1, (w - kw) // sw + 1
  if ho < 1 or wo < 1:
    raise ValueError(f"conv2d: input {h}x{w} is smaller than the kernel {kh}x{kw}")
  # patches[b, i, j, dy, dx, c] = x[b, s*i + dy, s*j + dx, c]
  rows = [x[:, dy:dy + sh * (ho - 1) + 1:sh] for dy in range(kh)]
  patches = jnp.stack([jnp.stack([r[:, :, dx:dx + sw * (wo - 1) + 1:sw] for dx in range(kw)], 3)
                       for r in rows], 3)  # [b, ho, wo, kh, kw, cin]
  return jnp.einsum("bhwyxc,yxco->bhwo", patches, kernel)


def conv_transpose2d(x: jax.Array, kernel: jax.Array, strides: Tuple[int, int],
                     padding: str) -> jax.Array:
  """NHWC transposed conv, as ``lax.conv_transpose(..., transpose_kernel=False)``, via one GEMM.

  Input pixel i meets kernel tap t at output o = s*i + pa - t (pa: lax's padding before the
  dilated input). With t' = k - 1 - t (a flipped kernel) the taps land at u = s*i + t' of a
  'full' output of length s*(H-1) + k, and the result is full[o + k - 1 - pa]. Needs k % s == 0
  (the paper's 4x4 / stride 2): then t' = s*q + r, u = s*(i + q) + r, and the overlap-add is
  k/s x k/s shifted adds of [H, s] blocks.
  """
  kh, kw, cin, cout = kernel.shape
  sh, sw = strides
  if kh % sh or kw % sw:
    raise ValueError(f"conv_transpose2d needs kernel % stride == 0, got {kh}x{kw} / {sh}x{sw}")
  b, h, w, _ = x.shape
  flipped = kernel[::-1, ::-1]
  qh, qw = kh // sh, kw // sw
  y = jnp.einsum("bhwc,yxco->bhwyxo", x, flipped)  # [b, h, w, kh, kw, cout]
  y = y.reshape(b, h, w, qh, sh, qw, sw, cout)
  full = None
  for a in range(qh):
    for c in range(qw):
      part = jnp.pad(y[:, :, :, a, :, c], ((0, 0), (a, qh - 1 - a), (c, qw - 1 - c),
                                            (0, 0), (0, 0), (0, 0)))
      full = part if full is None else full + part  # [b, h+qh-1, w+qw-1, sh, sw, cout]
  hf, wf = h + qh - 1, w + qw - 1
  full = full.transpose(0, 1, 3, 2, 4, 5).reshape(b, hf * sh, wf * sw, cout)

  def crop(size, k, s):
    pa, pb = _transpose_pads(k, s, padding)
    out = (size - 1) * s + 1 + pa + pb - k + 1
    start = k - 1 - pa
    return start, out

  (y0, ho), (x0, wo) = crop(h, kh, sh), crop(w, kw, sw)
  if y0 < 0 or x0 < 0:
    raise ValueError(f"conv_transpose2d: padding {padding!r} pads more than the kernel")
  return full[:, y0:y0 + ho, x0:x0 + wo]


def _transpose_pads(k: int, s: int, padding: str) -> Tuple[int, int]:
  """lax.conv_transpose's padding of the dilated input for 'SAME' / 'VALID'."""
  if padding == "SAME":
    pad_len = k + s - 2
    pad_a = k - 1 if s > k - 1 else -(-pad_len // 2)
  elif padding == "VALID":
    pad_len = k + s - 2 + max(k - s, 0)
    pad_a = k - 1
  else:
    raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")
  return pad_a, pad_len - pad_a


class _MatmulLayer(nn.Module):
  """Parameters as ``nn.Conv`` / ``nn.ConvTranspose`` (lecun-normal kernel, zero bias)."""
  features: int
  kernel_size: Tuple[int, int]
  strides: Tuple[int, int] = (1, 1)
  padding: str = "SAME"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  op = None  # conv2d or conv_transpose2d: set by the subclasses below

  @nn.compact
  def __call__(self, x):
    kh, kw = self.kernel_size
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (kh, kw, x.shape[-1], self.features), self.param_dtype)
    bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
    y = self.op(x.astype(self.dtype), kernel.astype(self.dtype), tuple(self.strides), self.padding)
    return y + bias.astype(self.dtype)


class MatmulConv(_MatmulLayer):
  """Drop-in for ``nn.Conv(features, kernel_size, strides, padding)`` (same params, same math)."""
  op = staticmethod(conv2d)


class MatmulConvTranspose(_MatmulLayer):
  """Drop-in for ``nn.ConvTranspose(features, kernel_size, strides, padding)``."""
  op = staticmethod(conv_transpose2d)


def conv_layer(impl: str):
  """The conv module class of ``network.conv_impl``."""
  if impl not in CONV_IMPLS:
    raise ValueError(f"conv_impl must be one of {', '.join(CONV_IMPLS)}, got {impl!r}")
  return nn.Conv if impl == "xla" else MatmulConv


def conv_transpose_layer(impl: str):
  if impl not in CONV_IMPLS:
    raise ValueError(f"conv_impl must be one of {', '.join(CONV_IMPLS)}, got {impl!r}")
  return nn.ConvTranspose if impl == "xla" else MatmulConvTranspose
