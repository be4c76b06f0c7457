"""``python -m sfjax.bench train``: SF-RL updates/s of the paper's network at batch 64.

One *update* is what the trainer does per batch: one Adam step on Eq. 6 (θψ, from a transition
batch) and one on Eq. 7 (θφ, θd, ω, from a reward batch). Timed as a ``lax.scan`` of updates on
device-resident random batches (the replay's sampling is not part of it), for 1 seed and for K
seeds vmapped into one program, in float32 (the reference) and in the configured compute dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from sfjax.agent import losses
from sfjax.agent.networks import SFNetwork


def make_update(net: SFNetwork, lr: float, gamma: float = 0.99):
    opt = optax.adam(lr)

    def split(params):
        psi = {"psi": params["psi"]}
        rest = {k: v for k, v in params.items() if k != "psi"}
        return psi, rest

    def init(rng, obs):
        params = net.init(rng, obs[:1])["params"]
        psi, rest = split(params)
        return params, psi["psi"], (opt.init(psi), opt.init(rest))

    def update(carry, batch):
        params, target_psi, (opt_psi, opt_rest) = carry
        obs, act, rew, disc, next_obs = batch
        # Eq. 6 on θψ: φ is not differentiated (SFNetwork feeds ψ a stop-gradient φ).
        phi_t = net.apply({"params": params}, next_obs, method=net.phi)
        psi_target = net.apply({"params": {**params, "psi": target_psi}}, phi_t, method=net.psi)
        omega = params["omega"]["w"]

        def loss_psi(psi_params):
            p = {**params, **psi_params}
            phi_tm1 = net.apply({"params": p}, obs, method=net.phi)
            psi_tm1 = net.apply({"params": p}, phi_tm1, method=net.psi)
            return jnp.mean(jax.vmap(losses.sf_td_loss, (0, 0, 0, 0, 0, 0, None))(
                phi_tm1, act, disc * gamma, phi_t, psi_tm1, psi_target, omega))

        psi_p, rest_p = split(params)
        g = jax.grad(loss_psi)(psi_p)
        up, opt_psi = opt.update(g, opt_psi, psi_p)
        psi_p = optax.apply_updates(psi_p, up)

        # Eq. 7 on θφ, θd, ω: reward regression on the arrival state plus reconstruction.
        def loss_rest(rest):
            p = {**rest, **psi_p}
            phi = net.apply({"params": p}, next_obs, method=net.phi)
            s_hat = net.apply({"params": p}, phi, method=net.decode)
            s = net.apply({"params": p}, next_obs, method=net.recon_target)
            return jnp.mean(jax.vmap(losses.reward_recon_loss, (0, 0, None, 0, 0))(
                rew, phi, rest["omega"]["w"], s, s_hat))

        g = jax.grad(loss_rest)(rest_p)
        up, opt_rest = opt.update(g, opt_rest, rest_p)
        rest_p = optax.apply_updates(rest_p, up)
        return ({**rest_p, **psi_p}, target_psi, (opt_psi, opt_rest)), None

    return init, update


def random_batch(rng, batch, obs_shape, num_actions=4):
    k = jax.random.split(rng, 5)
    obs = jax.random.randint(k[0], (batch, *obs_shape), 0, 256, jnp.int32).astype(jnp.uint8)
    nxt = jax.random.randint(k[1], (batch, *obs_shape), 0, 256, jnp.int32).astype(jnp.uint8)
    act = jax.random.randint(k[2], (batch,), 0, num_actions)
    rew = jax.random.normal(k[3], (batch,)) * 0.1
    disc = (jax.random.uniform(k[4], (batch,)) > 0.05).astype(jnp.float32)
    return obs, act, rew, disc, nxt


def run(args, command, record, timeit):
    obs_shape = (64, 64, 4)
    batch, n_upd, K = 64, 20, args.seeds
    out = []
    for dtype_name in ("float32", "bfloat16"):
        net = SFNetwork(obs_shape=obs_shape, dtype=getattr(jnp, dtype_name))
        init, update = make_update(net, 2.5e-5)
        b = random_batch(jax.random.PRNGKey(1), batch, obs_shape)
        carry = init(jax.random.PRNGKey(0), b[0])
        batches = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_upd, *x.shape)), b)

        @jax.jit
        def many(carry, batches):
            return jax.lax.scan(update, carry, batches)[0]

        t1 = timeit(many, carry, batches, reps=args.reps)
        tag = "" if dtype_name == "bfloat16" else ".float32"
        out.append(record(f"train.sf.updates_per_s.1seed{tag}", n_upd / t1, "updates/s", 1, "-", command,
                          batch=batch, dtype=dtype_name))
        carries = jax.vmap(init, (0, None))(jax.random.split(jax.random.PRNGKey(0), K), b[0])
        kb = jax.tree.map(lambda x: jnp.broadcast_to(x, (K, *x.shape)), batches)
        manyk = jax.jit(jax.vmap(lambda c, bb: jax.lax.scan(update, c, bb)[0]))
        tk = timeit(manyk, carries, kb, reps=args.reps)
        out.append(record(f"train.sf.updates_per_s{tag}", K * n_upd / tk, "updates/s", K, "-", command,
                          batch=batch, dtype=dtype_name, seeds=K))
    return out
