"""The conv layers of the networks (Flax linen) over the convolutions of ``sfjax.kernels.conv``.

Drop-ins for ``nn.Conv`` / ``nn.ConvTranspose``: the same parameters ({'kernel': [kh, kw, cin, cout],
'bias': [cout]}, the same initialisers), computed as GEMMs (``MatmulConv``, ``MatmulConvTranspose``)
or as implicit GEMMs (``ImplicitConv``, ``ImplicitConvTranspose``: the kernels of
``sfjax.kernels.implicit_gemm``). ``conv_layer`` / ``conv_transpose_layer`` map
``network.conv_impl`` to the module class. tests/test_layers.py checks outputs and gradients
against ``nn.Conv`` / ``nn.ConvTranspose``.
"""

from __future__ import annotations

from typing import Any, Tuple

import flax.linen as nn
import jax.numpy as jnp

from sfjax.agent.config import CONV_IMPLS, KERNEL_LAYOUTS
from sfjax.kernels.conv import (
    blocks_order,
    conv2d,
    conv2d_implicit,
    conv_transpose2d,
    conv_transpose2d_implicit,
    taps_order,
)

Dtype = Any


GEMM_ORDERS = {"taps": taps_order, "blocks": blocks_order}


class _MatmulLayer(nn.Module):
    """Parameters as ``nn.Conv`` / ``nn.ConvTranspose`` (lecun-normal kernel, zero bias).

    ``kernel_layout='gemm'``: a layer whose op has a GEMM operand form (``gemm_form``) stores its
    kernel in that form instead of [kh, kw, cin, cout] (``taps_order`` / ``blocks_order`` of the
    same lecun-normal draw, so the network is the same function at init; ``taps_to_hwio`` /
    ``blocks_to_hwio`` map a kernel back). Why: the operand is otherwise re-laid out from the f32 kernel on every pass,
    forward and backward, and the kernel's gradient laid back (scripts/aot_gpu.py of commit df03f4a: 1.6 GB of the
    16-seed update for the paper decoder's 2x2 and 4x4 layers); stored in operand order, the f32 ->
    bf16 cast is the only copy and the gradient comes out of the GEMM in the parameter's order."""

    features: int
    kernel_size: Tuple[int, int]
    strides: Tuple[int, int] = (1, 1)
    padding: str = "SAME"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    kernel_layout: str = "hwio"
    # Only declare the parameters and return (kernel, bias) as ``op`` would get them (cast to
    # ``dtype``; the kernel in ``gemm_form``'s operand order, converted from hwio where stored so):
    # for ``implicit_chain.deconv_chain``, which computes several layers at once. x: anything with
    # the input's .shape.
    params_only: bool = False

    op = None  # conv2d or conv_transpose2d: set by the subclasses below
    fuses_bias = False  # op(..., bias=) adds the bias itself (the implicit kernels)

    def gemm_form(self, x_shape):
        """'taps' / 'blocks': the operand form ``op`` takes for this input under
        kernel_layout='gemm'; None: the kernel stays [kh, kw, cin, cout]."""
        return None

    @nn.compact
    def __call__(self, x):
        if self.kernel_layout not in KERNEL_LAYOUTS:
            raise ValueError(f"kernel_layout must be one of {', '.join(KERNEL_LAYOUTS)}, got {self.kernel_layout!r}")
        kh, kw = self.kernel_size
        hwio, strides = (kh, kw, x.shape[-1], self.features), tuple(self.strides)
        form = self.gemm_form(x.shape) if self.kernel_layout == "gemm" else None
        if form is None:
            kernel = self.param("kernel", nn.initializers.lecun_normal(), hwio, self.param_dtype)
            kw_op = {}
        else:
            order = GEMM_ORDERS[form]
            kernel = self.param(
                "kernel", lambda rng: order(nn.initializers.lecun_normal()(rng, hwio, self.param_dtype), strides)
            )
            kw_op = dict(layout="gemm")
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype).astype(self.dtype)
        if self.params_only:
            kernel = kernel.astype(self.dtype)
            form = self.gemm_form(x.shape)
            if form is not None and self.kernel_layout == "hwio":
                kernel = GEMM_ORDERS[form](kernel, strides)
            return kernel, bias
        if self.fuses_bias:
            kw_op["bias"] = bias
        y = self.op(x.astype(self.dtype), kernel.astype(self.dtype), strides, self.padding, **kw_op)
        return y if self.fuses_bias else y + bias


class MatmulConv(_MatmulLayer):
    """Drop-in for ``nn.Conv(features, kernel_size, strides, padding)`` (same params, same math)."""

    op = staticmethod(conv2d)


class MatmulConvTranspose(_MatmulLayer):
    """Drop-in for ``nn.ConvTranspose(features, kernel_size, strides, padding)``."""

    op = staticmethod(conv_transpose2d)

    def gemm_form(self, x_shape):
        return "taps"


BLOCKS_MIN_SIZE = 8  # deconv inputs smaller than this keep the tap form (see ImplicitConvTranspose)


class ImplicitConv(_MatmulLayer):
    """``nn.Conv`` as an implicit GEMM (``conv2d_implicit``: Pallas on the GPU, XLA elsewhere)."""

    op = staticmethod(conv2d_implicit)
    fuses_bias = True


def _implicit_small(x_shape) -> bool:
    return min(x_shape[1], x_shape[2]) < BLOCKS_MIN_SIZE


def _implicit_or_taps(x, kernel, strides, padding, layout="hwio", bias=None):
    if _implicit_small(x.shape):
        y = conv_transpose2d(x, kernel, strides, padding, layout=layout)
        return y if bias is None else y + bias
    return conv_transpose2d_implicit(x, kernel, strides, padding, layout=layout, bias=bias)


class ImplicitConvTranspose(_MatmulLayer):
    """``nn.ConvTranspose`` as an implicit GEMM (``conv_transpose2d_implicit``) from
    ``BLOCKS_MIN_SIZE`` up; below it (the paper decoder's 2x2 and 4x4 inputs) the border and junk
    blocks would be 4x and 2.25x the products, and the tap form's tensor is small there."""

    op = staticmethod(_implicit_or_taps)
    fuses_bias = True

    def gemm_form(self, x_shape):
        return "taps" if _implicit_small(x_shape) else "blocks"


def conv_layer(impl: str):
    """The conv module class of ``network.conv_impl`` ('chain': 'implicit' a layer at a time; the
    Decoder takes its block-form deconvolutions together, ``implicit_chain``)."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl must be one of {', '.join(CONV_IMPLS)}, got {impl!r}")
    if impl in ("implicit", "chain"):
        return ImplicitConv
    return nn.Conv if impl == "xla" else MatmulConv  # the encoder's convs are GEMMs in every other impl


def conv_transpose_layer(impl: str):
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl must be one of {', '.join(CONV_IMPLS)}, got {impl!r}")
    return dict(
        xla=nn.ConvTranspose,
        matmul=MatmulConvTranspose,
        implicit=ImplicitConvTranspose,
        chain=ImplicitConvTranspose,
    )[impl]
