"""The networks of Fig. 3 (Flax linen): φ encoder, decoder d(φ), ω, ψ heads and the B^i maps.

Data conventions (docs/DESIGN.md): observations are [B, H, W, C] channels-last with
C = 4 stacked frames x channels-per-frame, oldest frame first. uint8 images are scaled to [0, 1]
inside the network; float32 depth (metres) is multiplied by ``depth_scale`` (default 1/5, so the
maze's few metres land near [0, 1]). The reconstruction target of Eq. 7 is that same scaled
observation (``preprocess_obs(obs, depth_scale)`` or ``SFNetwork.recon_target``).

Precision: every module takes ``dtype`` (the compute dtype, e.g. ``jnp.bfloat16``) and keeps its
parameters in ``param_dtype`` (fp32 by default). The two reductions that decide actions and
rewards, φᵀω and ψᵀω, are always done in fp32: Q-values of neighbouring actions differ by about one
step cost (0.04), which bf16's 8-bit mantissa cannot resolve once |Q| is near 1.

Parameter tree of ``SFNetwork`` (``params = variables['params']``)::

    'phi':     {'conv_0', 'conv_1', 'conv_2': {'kernel', 'bias'}, 'fc': {'kernel', 'bias'}}   θ_φ
    'decoder': {'fc': {...}, 'up_0' ... 'up_{n-1}': {'kernel', 'bias'}}                       θ_d
    'omega':   {'w': [d]}                                                                   ω^k
    'psi':     {'w1': [K, d, h], 'b1': [K, h], 'w2': [K, h, A*d], 'b2': [K, A*d]}           θ_ψ^1..K
    'B':       {'w': [K, d, d]}  (identity at init)                                         B^1..K

K = ``num_tasks`` (K_max, a fixed number of task slots so shapes never change between transfer
stages); slot i holds task i (0-based). ``DQNNetwork`` is {'phi', 'q'} and ``SupervisedNetwork``
is {'phi', 'logits'}, with 'phi' laid out exactly as above, so freezing the conv layers
(DQN-FixFeature) is a mask on params['phi']['conv_*'] and stage k starts from a copy of stage k-1's
tree (see ``sfjax.agent.tasks``).
"""

from __future__ import annotations

from typing import Any, ClassVar, Optional, Sequence, Tuple, Union

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from sfjax.agent import layers
from sfjax.kernels import implicit_chain

Dtype = Any
IntOrPair = Union[int, Tuple[int, int]]

DEFAULT_DEPTH_SCALE = 1.0 / 5.0


def preprocess_obs(obs: jax.Array, depth_scale: float = DEFAULT_DEPTH_SCALE, dtype: Dtype = jnp.float32) -> jax.Array:
    """Scales an observation stack: uint8 images / 255 -> [0, 1]; float depth (m) * depth_scale."""
    if obs.dtype == jnp.uint8:
        x = obs.astype(jnp.float32) / 255.0
    else:
        x = obs.astype(jnp.float32) * depth_scale
    return x.astype(dtype)


def unit_norm(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x / ||x|| over the last axis, in fp32 (a bf16 sum of 512 squares loses digits)."""
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(x), axis=-1, keepdims=True), eps * eps))


def layer_impls(conv_impl: Union[str, Sequence[str]], n: int) -> Tuple[str, ...]:
    """The conv_impl of each of ``n`` layers: one name for all, or a sequence of ``n`` names."""
    if isinstance(conv_impl, str):
        return (conv_impl,) * n
    if len(conv_impl) != n:
        raise ValueError(f"conv_impl {tuple(conv_impl)} names {len(conv_impl)} layers; the encoder has {n}")
    return tuple(conv_impl)


def _pair(v: IntOrPair) -> Tuple[int, int]:
    return (v, v) if isinstance(v, int) else tuple(v)


class Encoder(nn.Module):
    """φ(s; θ_φ): the CNN of Fig. 3, three conv layers (ReLU each), flatten, Dense ``fc_width``.

    Default is the paper's: 32 8x8/4, 64 4x4/2, 64 3x3/1 (the Mnih et al. 2015 DQN torso), VALID
    padding as in that DQN (64x64 -> 15 -> 6 -> 4, so 1024 inputs to the 512-unit layer). Tiny
    test frames (16x16) need ``padding='SAME'`` or smaller kernels.

    ``fc_relu`` -- whether the 512-unit output has a ReLU. For SF-RL φ it is off (``SFNetwork``):
    the caption puts the rectifier after the conv layers only, and φ is used linearly everywhere
    downstream: R ≈ φᵀω (the -0.04 step cost needs no all-positive basis), the SF TD target
    φ_s + γψ is a linear regression target, and Eq. 11 regresses φ^i ≈ B^i φ^k, which a linear map
    cannot do onto ReLU-clipped targets with exact zeros; a linear layer also has no dead units,
    which would permanently remove reward-basis directions. The DQN and supervised baselines keep
    the ReLU of Mnih et al. 2015 because their 512 units are a hidden layer before a linear read-out.
    """

    features: Sequence[int] = (32, 64, 64)
    kernels: Sequence[IntOrPair] = (8, 4, 3)
    strides: Sequence[IntOrPair] = (4, 2, 1)
    padding: str = "VALID"
    fc_width: int = 512
    fc_relu: bool = False
    depth_scale: float = DEFAULT_DEPTH_SCALE
    normalize: bool = False  # φ / ||φ|| (fp32): SF-RL's agent.phi_norm="l2"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    conv_impl: Union[str, Tuple[str, ...]] = "xla"  # one for every layer, or one per layer

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        chex.assert_rank(obs, 4)
        x = preprocess_obs(obs, self.depth_scale, self.dtype)
        impls = layer_impls(self.conv_impl, len(self.features))
        for i, (f, k, s) in enumerate(zip(self.features, self.kernels, self.strides)):
            x = layers.conv_layer(impls[i])(
                f,
                _pair(k),
                _pair(s),
                padding=self.padding,
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                name=f"conv_{i}",
            )(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        x = nn.Dense(self.fc_width, dtype=self.dtype, param_dtype=self.param_dtype, name="fc")(x)
        x = nn.relu(x) if self.fc_relu else x
        if self.normalize:
            return unit_norm(x)
        return x


class Decoder(nn.Module):
    """d(φ; θ_d): Dense to (H/2^n, W/2^n, widths[0]), then n = len(widths)+1 up-sampling layers.

    Paper: five de-convolutions of {512, 256, 128, 64, 4} features, each doubling the spatial size,
    so for 64x64 frames the Dense produces 2x2x512. The layers are ``widths`` followed by one to
    ``out_shape[-1]`` (the observation's channels); ReLU after the Dense and every layer but the
    last, which is linear because the target (scaled depth) is not bounded to [0, 1].

    ``upsample='deconv'``: ConvTranspose 4x4 stride 2 (the paper). ``'resize_conv'``: nearest x2
    then a 3x3 conv -- the same widths, about 10x faster to differentiate on XLA:CPU
    (docs: shared/notes/measured.md) and free of checkerboard artefacts.
    """

    out_shape: Tuple[int, int, int] = (64, 64, 4)
    widths: Sequence[int] = (512, 256, 128, 64)
    upsample: str = "deconv"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    conv_impl: str = "xla"
    kernel_layout: str = "hwio"  # layers._MatmulLayer: 'gemm' stores the deconv kernels in GEMM order

    def _chain_start(self, x_shape, out_widths):
        """conv_impl='chain': the first layer of the block-form run (inputs from
        ``layers.BLOCKS_MIN_SIZE`` up) that ``implicit_chain`` computes together, if it fits
        (``implicit_chain.fits``) and has two layers or more; else None (each layer alone)."""
        if self.conv_impl != "chain" or self.upsample != "deconv":
            return None
        _, h, w, _ = x_shape
        for i in range(len(out_widths)):
            if min(h, w) * 2**i >= layers.BLOCKS_MIN_SIZE:
                widths = [out_widths[i - 1] if i else x_shape[-1]] + list(out_widths[i:])
                ok = len(out_widths) - i >= 2 and implicit_chain.fits(widths, (4, 4), (2, 2), "SAME")
                return i if ok else None
        return None

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        chex.assert_rank(phi, 2)
        h, w, c = self.out_shape
        n = len(self.widths) + 1
        f = 2**n
        if h % f or w % f:
            raise ValueError(
                f"Decoder: frame {h}x{w} is not divisible by 2^{n}={f} "
                f"({n} up-sampling layers); use fewer decoder widths."
            )
        if self.upsample not in ("deconv", "resize_conv"):
            raise ValueError(f"unknown upsample {self.upsample!r}")
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        dkw = dict(kw, kernel_layout=self.kernel_layout) if self.kernel_layout != "hwio" else kw
        z = nn.Dense((h // f) * (w // f) * self.widths[0], name="fc", **kw)(phi)
        z = z.reshape((phi.shape[0], h // f, w // f, self.widths[0]))  # z: a pre-activation, x = relu(z)
        x = nn.relu(z)
        out_widths = list(self.widths) + [c]
        conv, deconv = layers.conv_layer(self.conv_impl), layers.conv_transpose_layer(self.conv_impl)
        chain = self._chain_start(x.shape, out_widths)
        for i, feat in enumerate(out_widths):
            if i == chain:  # the rest as one chain of kernels (implicit_chain), the same parameters
                specs = []
                for j in range(i, len(out_widths)):
                    size = (
                        x.shape[1] * 2 ** (j - i),
                        x.shape[2] * 2 ** (j - i),
                        out_widths[j - 1] if j else x.shape[-1],
                    )
                    specs.append(
                        deconv(out_widths[j], (4, 4), (2, 2), padding="SAME", name=f"up_{j}", params_only=True, **dkw)(
                            jax.ShapeDtypeStruct((x.shape[0],) + size, x.dtype)
                        )
                    )
                return implicit_chain.deconv_chain(
                    z.astype(self.dtype), [k for k, _ in specs], [b for _, b in specs], relu_input=True
                )  # the ReLU before it, in its kernels
            if self.upsample == "deconv":
                x = deconv(feat, (4, 4), (2, 2), padding="SAME", name=f"up_{i}", **dkw)(x)
            else:
                x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest-neighbour x2
                x = conv(feat, (3, 3), padding="SAME", name=f"up_{i}", **kw)(x)
            if i < len(out_widths) - 1:
                z, x = x, nn.relu(x)
        return x


class RewardWeights(nn.Module):
    """ω: R(s) ≈ φ_sᵀω, a plain [d] vector in params['omega']['w'], the product taken in fp32.

    Init N(0, 1/d) -- what ``Dense(1, use_bias=False)`` would use -- so that the initial greedy
    policy is not an all-ties argmax (which would always pick action 0, stand still).
    """

    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        d = phi.shape[-1]
        w = self.param("w", nn.initializers.normal(stddev=d**-0.5), (d,), self.param_dtype)
        return phi.astype(jnp.float32) @ w.astype(jnp.float32)


def _identity_stack(key, shape, dtype=jnp.float32):
    del key
    k, d, d2 = shape
    return jnp.broadcast_to(jnp.eye(d, d2, dtype=dtype), (k, d, d2))


class FeatureMaps(nn.Module):
    """B^1..B^K: one d x d linear map per task slot, φ^i ≈ B^i φ^k, initialised to the identity.

    params['B']['w'] is [K, d, d]; ``__call__(phi [..., d]) -> [..., K, d]`` gives B^i φ for every
    slot i, in fp32. Slot k (the current task) must stay I (B^k = I in the paper);
    ``tasks.slot_update_mask`` keeps it (and unused slots) out of training.
    """

    num_tasks: int = 1
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        d = phi.shape[-1]
        w = self.param("w", _identity_stack, (self.num_tasks, d, d), self.param_dtype)
        # fp32 regardless of ``dtype``: d x d per slot is cheap next to the convolutions, and the
        # Eq. 11 residuals φ^i - B^i φ^k it is fitted on are small.
        return jnp.einsum("kij,...j->...ki", w.astype(jnp.float32), phi.astype(jnp.float32))


class SFHead(nn.Module):
    """ψ(φ, a; θ_ψ): two Dense layers, output one d-dim successor feature per action.

    Multi-task: ``num_heads`` = K fully separate two-layer heads whose parameters are stacked on a
    leading K axis ({'w1': [K, d, h], 'b1', 'w2': [K, h, A*d], 'b2'}), not one hidden layer shared
    by K output layers. Why: (a) Eq. 9 evaluates a *preserved* old network ψ^i(B^i φ^k); a hidden
    layer shared with task k would keep changing ψ^i; (b) snapshotting, copying head k-1 into k
    and masking are then plain indexing of one axis, with a traced head index (no retrace);
    (c) the heads are small next to the decoder, so K copies cost little.

    ``__call__(phi, head)``: phi [B, d] and an int (or traced int) head -> [B, A, d];
    head=None -> every head, [B, K, A, d]; phi [B, K, d] (a separate input per head, as in Eq. 9)
    with head=None -> [B, K, A, d].
    """

    num_actions: int = 4
    hidden: int = 512
    num_heads: int = 1
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, phi: jax.Array, head: Optional[Union[int, jax.Array]] = None) -> jax.Array:
        d = phi.shape[-1]
        k, h, a = self.num_heads, self.hidden, self.num_actions
        init = nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,))
        w1 = self.param("w1", init, (k, d, h), self.param_dtype)
        b1 = self.param("b1", nn.initializers.zeros, (k, h), self.param_dtype)
        w2 = self.param("w2", init, (k, h, a * d), self.param_dtype)
        b2 = self.param("b2", nn.initializers.zeros, (k, a * d), self.param_dtype)
        cast = lambda t: t.astype(self.dtype)
        x = cast(phi)
        if head is not None:
            chex.assert_rank(phi, 2)
            y = nn.relu(x @ cast(w1[head]) + cast(b1[head]))
            y = y @ cast(w2[head]) + cast(b2[head])
            return y.reshape((phi.shape[0], a, d))
        if phi.ndim == 2:
            y = nn.relu(jnp.einsum("bd,kdh->bkh", x, cast(w1)) + cast(b1))
        else:
            chex.assert_rank(phi, 3)
            y = nn.relu(jnp.einsum("bkd,kdh->bkh", x, cast(w1)) + cast(b1))
        y = jnp.einsum("bkh,khe->bke", y, cast(w2)) + cast(b2)
        return y.reshape((phi.shape[0], k, a, d))


class SFNetwork(nn.Module):
    """The whole SF-RL model of Fig. 3. Use its methods through ``apply(..., method=...)``.

    phi(obs) -> [B, d]; decode(phi) -> [B, H, W, C]; reward(phi) -> [B] (φᵀω, fp32);
    psi(phi, head=0) -> [B, A, d]; psi_all(phi) -> [B, K, A, d]; map_features(phi) -> [B, K, d]
    (B^i φ); q(obs, head=0) -> [B, A] (ψᵀω, fp32); recon_target(obs) -> scaled obs (fp32);
    __call__(obs) -> dict of all of them, Q from head 0 (use it for ``init``). ``head`` may be a
    traced int: in transfer stage k pass k (``tasks.q_current_task``); params['omega'] is ω^k.
    d = ``feature_dim``, K = ``num_tasks``, A = ``num_actions``; the decoder needs H and W
    divisible by 2^(len(decoder_widths) + 1).

    ``stop_phi_grad_in_psi`` (default True): ψ sees stop_gradient(φ), because Eq. 6 / 10 optimise
    θ_ψ only and φ is shaped by Eq. 7 / 11 alone. Letting the SF TD error into θ_φ would also offer
    it the trivial minimiser φ ≡ 0.

    ``phi_norm`` (default False, the paper): φ divided by its norm (``unit_norm``), so ||φ|| = 1
    and ψ's TD target φ + γψ is bounded by 1/(1-γ) whatever the encoder's scale (agent.phi_norm;
    docs/RESULTS.md, "SF-RL that learns").
    """

    # the collections this model multiplies in fp32 whatever ``dtype`` (RewardWeights, FeatureMaps):
    # the update's bf16 working copy of the weights leaves them out (update.py, "Working copy")
    fp32_params: ClassVar[Tuple[str, ...]] = ("omega", "B")
    obs_shape: Tuple[int, int, int] = (64, 64, 4)
    num_actions: int = 4
    conv_features: Sequence[int] = (32, 64, 64)
    conv_kernels: Sequence[IntOrPair] = (8, 4, 3)
    conv_strides: Sequence[IntOrPair] = (4, 2, 1)
    conv_padding: str = "VALID"
    feature_dim: int = 512
    phi_relu: bool = False
    decoder_widths: Sequence[int] = (512, 256, 128, 64)
    upsample: str = "deconv"
    sf_hidden: int = 512
    num_tasks: int = 1
    depth_scale: float = DEFAULT_DEPTH_SCALE
    stop_phi_grad_in_psi: bool = True
    phi_norm: bool = False
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    conv_impl: str = "xla"
    kernel_layout: str = "hwio"

    def setup(self):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        self.encoder = Encoder(
            self.conv_features,
            self.conv_kernels,
            self.conv_strides,
            self.conv_padding,
            self.feature_dim,
            self.phi_relu,
            self.depth_scale,
            normalize=self.phi_norm,
            name="phi",
            conv_impl=self.conv_impl,
            **kw,
        )
        self.decoder = Decoder(
            tuple(self.obs_shape),
            self.decoder_widths,
            self.upsample,
            name="decoder",
            conv_impl=self.conv_impl,
            kernel_layout=self.kernel_layout,
            **kw,
        )
        self.reward_weights = RewardWeights(param_dtype=self.param_dtype, name="omega")
        self.sf_head = SFHead(self.num_actions, self.sf_hidden, self.num_tasks, name="psi", **kw)
        self.feature_maps = FeatureMaps(self.num_tasks, self.param_dtype, name="B")

    def phi(self, obs):
        chex.assert_shape(obs, (None, *self.obs_shape))
        return self.encoder(obs)

    def decode(self, phi):
        return self.decoder(phi)

    def reward(self, phi):
        return self.reward_weights(phi)

    def _psi_in(self, phi):
        return jax.lax.stop_gradient(phi) if self.stop_phi_grad_in_psi else phi

    def psi(self, phi, head=0):
        return self.sf_head(self._psi_in(phi), head)

    def psi_all(self, phi):
        return self.sf_head(self._psi_in(phi), None)

    def psi_grad_to_phi(self, phi, head=0):
        """ψ(φ, ·) with the gradient reaching φ: only for ``agent.sf_q_weight``'s Q loss (update.py),
        which a true reward anchors, so it offers no trivial φ ≡ 0."""
        return self.sf_head(phi, head)

    def map_features(self, phi):
        return self.feature_maps(phi)

    def q(self, obs, head=0):
        return self._q_from_psi(self.psi(self.phi(obs), head))

    def _q_from_psi(self, psi):
        # ψᵀω through the ω module itself (fp32 product): [..., d] -> [...].
        return self.reward_weights(psi)

    def recon_target(self, obs):
        return preprocess_obs(obs, self.depth_scale, jnp.float32)

    def __call__(self, obs):
        phi = self.phi(obs)
        psi = self.psi_all(phi)
        return dict(
            phi=phi,
            s_hat=self.decode(phi),
            reward=self.reward(phi),
            psi=psi,
            B_phi=self.map_features(phi),
            q=self._q_from_psi(psi[:, 0]),
        )


class _EncoderLinearHead(nn.Module):
    """The paper's CNN encoder (ReLU on its 512 units) and one linear layer of ``num_actions``
    outputs named ``head_name``: the DQN and Supervised baselines differ only in that name (and in
    their loss). params: {'phi': <as SFNetwork>, head_name: {'kernel': [512, A], 'bias': [A]}}."""

    head_name: ClassVar[str] = ""
    fp32_params: ClassVar[Tuple[str, ...]] = ()  # every collection computes in ``dtype``
    num_actions: int = 4
    conv_features: Sequence[int] = (32, 64, 64)
    conv_kernels: Sequence[IntOrPair] = (8, 4, 3)
    conv_strides: Sequence[IntOrPair] = (4, 2, 1)
    conv_padding: str = "VALID"
    feature_dim: int = 512
    phi_relu: bool = True
    depth_scale: float = DEFAULT_DEPTH_SCALE
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    conv_impl: Union[str, Tuple[str, ...]] = "xla"  # the encoder's: one name, or one per conv layer

    @nn.compact
    def __call__(self, obs):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        x = Encoder(
            self.conv_features,
            self.conv_kernels,
            self.conv_strides,
            self.conv_padding,
            self.feature_dim,
            self.phi_relu,
            self.depth_scale,
            name="phi",
            conv_impl=self.conv_impl,
            **kw,
        )(obs)
        return nn.Dense(self.num_actions, name=self.head_name, **kw)(x).astype(jnp.float32)


class DQNNetwork(_EncoderLinearHead):
    """DQN baseline (Mnih et al. 2015): the same CNN encoder (ReLU on the 512 units) + linear Q.

    params: {'phi': <as SFNetwork>, 'q': {'kernel': [512, A], 'bias': [A]}}. __call__ -> [B, A] fp32.
    """

    head_name: ClassVar[str] = "q"


class SupervisedNetwork(_EncoderLinearHead):
    """Supervised A* imitation baseline: the same CNN, its 512 units fed to softmax logits.

    params: {'phi': <as SFNetwork>, 'logits': {'kernel', 'bias'}}. __call__ -> logits [B, A] fp32
    (the softmax lives in ``losses.supervised_loss``).
    """

    head_name: ClassVar[str] = "logits"
