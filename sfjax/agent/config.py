"""Training configuration: one flat dataclass per concern, shared by the trainer and the CLI.

Paper values are marked (paper); where the paper is silent the choice and reason are given.
The CLI's config schema is made from these dataclasses (sfjax/cli/compose.py; the defaults live only
here), so ``python -m sfjax.train agent.lr=1e-4`` and ``AgentConfig(lr=1e-4)`` mean the same thing.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

from sfjax import rules

AGENTS = ("sf_rl", "dqn", "supervised")
MU_DTYPES = ("float32", "bfloat16")  # agent.adam_mu_dtype (agent/adam.py)
MU_ROUNDINGS = ("nearest", "stochastic")  # agent.adam_mu_rounding (agent/adam.py)
CONV_IMPLS = ("xla", "matmul", "implicit", "chain")  # network.conv_impl (agent/layers.py)
KERNEL_LAYOUTS = ("hwio", "gemm")  # network.kernel_layout (agent/layers.py)
GEMM_LAYOUT_IMPLS = ("matmul", "implicit", "chain")  # the conv_impls whose deconvs have a GEMM-order kernel
# How stage k > 1 starts from stage k-1:
#   none          - from scratch (SF-RL, DQN)
#   sf_transfer   - SF-RL-Transfer: θφ, θψ from k-1, new ψ^k head and ω^k, B^i; Eq. 10/11
#   omega         - first kind of transfer (new goal, same maze): learn only ω^k, ψ and φ fixed
#   omega_psi     - as omega, and ψ too
#   finetune      - DQN-Finetune: everything initialised from k-1 and trained
#   fix_features  - DQN-FixFeature: conv layers of φ frozen from k-1, the rest trained
TRANSFERS = ("none", "sf_transfer", "omega", "omega_psi", "finetune", "fix_features")
VALID_TRANSFERS = {
    "sf_rl": ("none", "sf_transfer", "omega", "omega_psi"),
    "dqn": ("none", "finetune", "fix_features"),
    "supervised": ("none", "finetune"),
}


# SF-RL as the paper's text: the four AgentConfig fields whose defaults are SF-RL's learning form
# (agent=sf_rl_paper / sf_rl_transfer_paper set these; docs/RESULTS.md, "SF-RL that learns").
SF_RL_PAPER = dict(sf_target="psi", phi_norm="none", sf_q_weight=0.0, recon_weight=1.0)


def is_sf_rl_paper(agent) -> bool:
    """Whether an agent (an AgentConfig or a run's config dict) is SF-RL in the paper's form. A key
    a config lacks counts as the paper's: runs from before the learning form have none of them."""
    get = agent.get if isinstance(agent, dict) else lambda k, d: getattr(agent, k, d)
    return all(get(k, v) == v for k, v in SF_RL_PAPER.items())


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    conv_features: Tuple[int, ...] = (32, 64, 64)  # (paper) Fig. 3
    conv_kernels: Tuple[int, ...] = (8, 4, 3)  # (paper)
    conv_strides: Tuple[int, ...] = (4, 2, 1)  # (paper)
    feature_dim: int = 512  # (paper) |φ|
    decoder_features: Tuple[int, ...] = (512, 256, 128, 64)  # (paper) + the observation's channels last
    decoder_upsample: str = "deconv"  # (paper) deconvolutions; "resize_conv" is ~10x faster on CPU
    psi_hidden: int = 512  # ψ: two FC layers (paper); hidden width not given, = |φ|
    dtype: str = "bfloat16"  # compute dtype on GPU (params and losses fp32); "float32" on CPU
    depth_scale: float = 0.2  # depth metres -> network input (1/5 m: Kinect range ~ [0, 5] m)
    # How conv layers are computed: "matmul" (the layers as batched GEMMs, sfjax/agent/layers.py)
    # or "xla" (lax convs, the reference). Same parameters, same math (tests/test_layers.py); only
    # speed differs. `python -m sfjax.bench train --seeds 8` on one H200, bf16, paper network:
    # matmul 731 updates/s for 1 seed and 1432 in total for 8 vmapped seeds; xla 630 and 469
    # (vmap turns per-seed conv weights into slow grouped convolutions). docs/results/bench.json.
    # "implicit": every conv and the deconvs from 8x8 up as implicit GEMMs (Pallas kernels on the
    # GPU, kernels/implicit_gemm.py). "chain": the same, with the decoder's block-form deconvs as
    # one chain whose kernels write the next layer's input layout themselves (kernels/
    # implicit_chain.py: 2.33 GB of layout moves fewer by count). Same parameters as "implicit".
    conv_impl: str = "matmul"
    # How the decoder's deconvolution kernels are stored: "hwio" ([kh, kw, cin, cout], as
    # nn.ConvTranspose) or "gemm" (in the order their GEMM reads them, layers.taps_order /
    # blocks_order: the same initial values, re-ordered, so the same network and the same
    # training; conv_impl matmul, implicit or chain). "gemm" removes the kernels' re-layouts from
    # every forward and backward pass (scripts/aot_gpu.py of commit df03f4a counts about 1 GB a 16-seed update); on
    # in preset=gpu_fast, off by default. A checkpoint holds the layout it was trained with.
    kernel_layout: str = "hwio"


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    kind: str = "sf_rl"  # sf_rl | dqn | supervised
    transfer: str = "none"  # see TRANSFERS; used for stages k > 1
    lr: float = 2.5e-5  # (paper) visual RL; 5e-5 depth; 2.5e-4 supervised
    batch_size: int = 64  # (paper)
    gamma: float = 0.99  # (silent) the usual DQN value; episodes are <= 500 steps
    # Updates between target-network copies. The paper: "every 5000 training steps", read as env
    # steps (the paper's "steps" elsewhere), at one update per 4 of them: 1,250 updates. Read as
    # updates (5,000), SF-RL learned Map2 half as well: 51 against 111 of 150 final successes, DQN
    # 42 against 47 (one H100, 3 seeds, docs/RESULTS.md, "SF-RL that learns").
    target_update_every: int = 1250
    update_every: int = 4  # (paper) one batch per 4 env steps, per learner
    learning_starts: int = 30000  # (paper) 3e4 env steps; 1e4 on the "real" maps
    replay_capacity: int = 100000  # (silent) transitions per task; frames are stored once
    eps_start: float = 1.0  # (silent) DQN's linear schedule...
    eps_end: float = 0.1  # ...to 0.1...
    eps_decay_steps: int = 100000  # ...over 1e5 env steps after learning starts
    eps_eval: float = 0.0  # greedy evaluation (the paper evaluates "the current policy")
    grad_clip: float = 10.0  # (silent) global-norm clipping, a common DQN safeguard
    # Weight of the reconstruction term of Eq. 7 (mean over pixels); 1 = the paper. 0.1 with the Q
    # loss above, which then carries most of φ's gradient (docs/RESULTS.md, "SF-RL that learns").
    recon_weight: float = 0.1
    b_weight: float = 1.0  # weight of Σ_i ||φ^i - B^i φ^k||² in Eq. 11
    train_old_heads: bool = True  # Eq. 10 over all ψ^i (True) or only ψ^k (paper's footnote)
    huber_delta: float = 1.0  # DQN loss
    double_dqn: bool = False  # (silent) plain DQN as in Mnih et al. 2015; SF-RL: a* from the online ψ
    # --- SF-RL's learning form. The paper's text is agent=sf_rl_paper: sf_target=psi, phi_norm=none,
    # sf_q_weight=0, recon_weight=1. The paper is silent on all four; the choices and their ablation
    # are in docs/RESULTS.md ("SF-RL that learns").
    # Target network: "full" copies θ_φ, θ_ψ and ω together every target_update_every updates; Eq. 6's
    # cumulant is φ⁻(s'), its bootstrap ψ⁻(φ⁻(s'), a*) with a* greedy on ψ⁻ᵀω⁻ (the DQN reading, as
    # DSR and Machado et al. 2020). "psi": only θ_ψ has a copy and φ(s') comes from the online θ_φ,
    # which every Eq. 7 step moves (the paper's text).
    sf_target: str = "full"
    # φ's scale: "l2" divides the encoder's output by its norm (||φ|| = 1, as Machado et al. 2020), so
    # ψ ≈ Σγ^t φ stays below 1/(1-γ) per state; "none" leaves the linear 512-unit layer unbounded.
    phi_norm: str = "l2"
    # Weight λ of a DQN loss (Huber, the true r_t) on Q = ψ(φ_s, a)ᵀω of the current head, whose
    # gradient reaches θ_ψ AND θ_φ (ω only scores), so control shapes φ as it shapes DQN's features,
    # not Eq. 7 alone. Target r + γ ψ⁻(φ⁻(s'), a*)ᵀω⁻ (with sf_target=full; with "psi" it reads the
    # online φ it moves and diverged on the CPU surrogate). Fused update only. 0 = the paper.
    sf_q_weight: float = 10.0
    supervised_samples: int = 160000  # (paper) 1.6e5 A*-labelled samples
    # Storage of float (depth) frames in the replay (and SF-RL's goal frames): float16 halves the
    # biggest array of a depth run (slots x capacity x 64x64 x 4 B = 3.3 GB per seed in float32
    # for map5_to_map6) at a spacing of <= 4 mm below 8 m, finer than the bf16 network input
    # (depth x 0.2) resolves; "float32" stores them as the env returns them.
    replay_float_dtype: str = "float16"
    # SF-RL reward-on-arrival keeps the frame each goal step arrived at (the auto-reset never
    # stores it) in a per-env ring of ceil(capacity x this) frames, instead of a second full ring:
    # no frame is lost unless an env reaches the goal more often than every 1 / this steps over
    # the replay's window (a lost one drops its transition, never mislabels it).
    goal_ring_fraction: float = 0.25
    max_tasks: int = 4  # K_max: fixed so that shapes never change between stages (the CLI
    #   lowers it to the task's number of stages: an unused slot costs a replay slot and a ψ head)
    # --- added by the trainer (sfjax/agent/trainer.py, update.py); the paper is silent on these.
    # Goal arrivals added to every D_R batch of Eq. 7 / 11 (SF-RL, reward-on-arrival): this many
    # states drawn uniformly from the current task's retained goal arrivals (replay.
    # sample_goal_arrivals, the frames GoalFrames keeps), beside the batch's own. 0 = D_R a uniform
    # draw from the replay, as every published run; the paper says only that D_R is "collected
    # experience data for rewards". Why one would: on Map4 a random walk reaches the goal about
    # once per 2,000 env steps, so a uniform 64-state D_R holds a goal state once per ~30
    # updates, and SF-RL's greedy policy there stood still from 40,000 steps to 600,000
    # (docs/RESULTS.md, "Map4 at 600,000 steps"; docs/notes/sf_rl_map4.md). Measured on a sparse CPU maze
    # (sfjax.analysis.goal_options): 8 goal states a batch make φᵀω fit the goal (+1.0 on every seed,
    # against -0.06 to 1.09 with uniform D_R) but do not make SF-RL learn the maze (61 against
    # 48 of 400 final successes, 8 seeds a side): the goal's value does not reach ψ.
    goal_samples: int = 0
    # Goal-arrival transitions (terminal, s_{t+1} the goal) added to every D_T batch of Eq. 6 /
    # 10, the current task's (replay.sample_goal_transitions); under the fused update they are in
    # D_R too. 0 = D_T uniform, as every published run. Why: ψ learns the goal's value only from
    # terminal transitions, as rare in D_T as goal states in D_R.
    goal_transitions: int = 0
    # Eq. 10 data for the old heads ψ^i, i < k: "current" = the current task's D^k_T for every
    # head (what the paper did, its footnote); "own" = head i on its own task's D^i_T (literal).
    old_head_data: str = "current"
    # Old-task Q at test time: 8 = (B^i ψ^i(φ^k))ᵀω^i with the live head (Eq. 8), 9 = the preserved
    # head ψ^i(B^i φ^k)ᵀω^i (Eq. 9), 0 = Eq. 8 if train_old_heads else Eq. 9. The paper offers
    # both and found them alike; here Eq. 9 keeps Map1 after Map1 -> Map2 (146 against 71 of 150,
    # the learning form; 118 against 71 in the paper's form), so it is the default. Every run
    # reports the other equation beside it (event final_test_other_eq).
    old_task_eq: int = 9
    # SF-RL: the Eq. 6 / 10 step and the Eq. 7 / 11 step from one pass on one shared batch (D_R =
    # its arrival states), each still with its own clipped Adam step: the same gradients as two
    # passes on that batch, φ(s_{t+1}) computed once (update.py, SFLearner.fused_grads). False:
    # two passes, D_R sampled independently of D_T. The paper alternates the two steps and does
    # not say whether their batches are shared; both batches are uniform draws from the replay.
    fused_update: bool = True
    # The dtype Adam's first moment μ is stored in (optax's mu_dtype: each step computes μ in
    # fp32 and rounds it when storing it; ν and the master weights stay fp32 under every choice:
    # bf16's 8-bit mantissa would lose ν's (1 - β2) = 0.001 increments). The paper names ADAM
    # only; float32 is plain Adam. bfloat16 moves 4 bytes less per parameter and step (the
    # optimiser is the largest part of the multi-seed update's traffic, docs/RESULTS.md); off by
    # default, on in preset=gpu_fast with adam_mu_rounding=stochastic (see there).
    adam_mu_dtype: str = "float32"
    # How a bf16 μ is rounded when stored: "nearest" (optax's cast) or "stochastic" (unbiased:
    # up or down at random, E[stored] = μ; adam.py says why). With μ in bf16 rounded to nearest,
    # 50 SF-RL updates put ω 1.1-1.65x further from float32's than μ in fp32 did, on five states
    # (docs/RESULTS.md); stochastic rounding is the usual remedy for a drifting low-precision
    # accumulator, and on an H100 it keeps ω as close as fp32 μ's. bfloat16 μ only. With the chain (preset=gpu_fast): 3,033 updates/s at 32 seeds, 0.2% below
    # nearest's, and Map3 learned as the default over 24 seeds a side (docs/RESULTS.md).
    adam_mu_rounding: str = "nearest"
    # Keep the weights in the compute dtype beside the fp32 master weights (TrainState.
    # compute_params, written by the optimiser step) and ψ⁻ in that dtype, so no update re-casts
    # them; only where network.dtype is not float32 (update.py, "Working copy"). Same values
    # as casting inside the update; the 16-seed update moves 0.7 GB less (13.30 -> 12.59 GB,
    # scripts/aot_gpu.py of commit df03f4a, implicit-gemm). False: cast inside every forward pass.
    weight_copy: bool = True


@dataclasses.dataclass(frozen=True)
class RunConfig:
    num_envs: int = 16  # batched envs acting in lock-step
    steps_per_stage: int = 300000  # env steps per stage (task)
    # Env steps of each stage, one entry per stage of the task (on the command line
    # 'run.stage_steps=[150000,600000]'); None: steps_per_stage for every stage. For protocols whose
    # stages differ in length, e.g. Map3 -> Map4 with the Map4 stage 4x the base's (docs/RESULTS.md).
    stage_steps: Optional[Tuple[int, ...]] = None
    eval_every: int = 10000  # (paper) env steps between tests
    eval_steps: int = 5000  # (paper) test steps per evaluation
    # Envs the periodic test runs in lock-step. The paper gives only the 5,000 test steps; the
    # statistic is the same for any count (episodes that start within eval_steps env steps in
    # total), but each test iteration is one latency-bound env step of the whole batch, so 64 envs
    # take ~79 iterations for the window where 16 took 313 (plus each counted episode's tail).
    eval_envs: int = 64
    final_test_episodes: int = 50  # (paper) 50 random starts
    test_seed: int = 12345  # the final test's starts come from this seed, never seen in training
    # Every final test again, ε-greedy at this ε (event final_test_eps; null: not run). The paper
    # gives no test ε; at agent.eps_eval=0 a policy that loops in place fails for the map's whole
    # step limit, and this second test shows how many failures are such loops.
    final_test_eps: Optional[float] = 0.05
    chunk_steps: int = 2000  # env steps per jitted chunk (a thin Python loop logs between chunks)
    seed: int = 0
    num_seeds: int = 1  # seeds vmapped into one program
    # Compile a stage's programs (periodic tests, chunk, final tests) in worker threads from its
    # start (sfjax.train), so the stage starts after the longest compile, not their sum, and its
    # end does not wait for the final tests' compiles; the next stage's programs (for its
    # abstract_state()) and its A* test are queued behind them, done while this stage trains.
    background_compile: bool = True
    # JAX's persistent compilation cache: "auto" (a directory .jaxcache beside the run directory,
    # shared by the runs and sweep jobs there, unless JAX_COMPILATION_CACHE_DIR or JAX's config
    # names one already), "off", or a directory. A second run of the same shapes loads its programs.
    compile_cache: str = "auto"


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    name: str = "map1"
    stages: Tuple[str, ...] = ("map1",)  # a task is a sequence of stages, one map (or layout path) each
    env_overrides: Optional[dict] = None  # make_env keyword overrides for every stage


def steps_of_stage(run: RunConfig, k: int) -> int:
    """Env steps of stage k: ``run.stage_steps[k]`` where given, else ``run.steps_per_stage``."""
    return int(run.steps_per_stage if run.stage_steps is None else run.stage_steps[k])


def check_mu_rounding(rounding: str, mu_dtype: str) -> None:
    """agent.adam_mu_rounding against the μ dtype it needs."""
    if rounding not in MU_ROUNDINGS:
        raise ValueError(f"agent.adam_mu_rounding={rounding!r} is not one of {', '.join(MU_ROUNDINGS)}")
    if rounding == "stochastic" and mu_dtype != "bfloat16":
        raise ValueError(
            f"agent.adam_mu_rounding=stochastic needs agent.adam_mu_dtype=bfloat16, got {mu_dtype!r} "
            "(a float32 μ is stored exactly)"
        )


# The agent's numbers that have an obvious range (``agent.<key>: problem (valid: ...)``).
AGENT_RULES = {
    "lr": rules.POSITIVE,
    "gamma": rules.Range(low=0, high=1, open_low=True),
    "batch_size": rules.COUNT,
    "grad_clip": rules.NON_NEGATIVE,  # 0: no clipping (adam.make_adam)
    "eps_start": rules.Range(low=0, high=1),
    "eps_end": rules.Range(low=0, high=1),
    "eps_eval": rules.Range(low=0, high=1),
    "eps_decay_steps": rules.Range(integer=True, low=0),
    "learning_starts": rules.Range(integer=True, low=0),
    "target_update_every": rules.COUNT,
    "replay_capacity": rules.COUNT,
    "recon_weight": rules.NON_NEGATIVE,
    "b_weight": rules.NON_NEGATIVE,
}


def validate(agent: AgentConfig, net: NetworkConfig, run: RunConfig, task: TaskConfig) -> None:
    """Fail fast, before any compile, with the valid choices."""
    for key in AGENT_RULES:
        bad = rules.problem(AGENT_RULES, key, getattr(agent, key))
        if bad:
            raise ValueError(f"agent.{bad}")
    if agent.kind not in AGENTS:
        raise ValueError(f"agent.kind={agent.kind!r} is not one of {', '.join(AGENTS)}")
    if agent.transfer not in VALID_TRANSFERS[agent.kind]:
        raise ValueError(
            f"agent.transfer={agent.transfer!r} is not valid for agent {agent.kind!r}; "
            f"choose one of {', '.join(VALID_TRANSFERS[agent.kind])}"
        )
    if net.decoder_upsample not in ("deconv", "resize_conv"):
        raise ValueError(f"network.decoder_upsample={net.decoder_upsample!r} is not one of deconv, resize_conv")
    if net.conv_impl not in CONV_IMPLS:
        raise ValueError(f"network.conv_impl={net.conv_impl!r} is not one of {', '.join(CONV_IMPLS)}")
    if net.kernel_layout not in KERNEL_LAYOUTS:
        raise ValueError(f"network.kernel_layout={net.kernel_layout!r} is not one of {', '.join(KERNEL_LAYOUTS)}")
    if net.kernel_layout == "gemm" and net.conv_impl not in GEMM_LAYOUT_IMPLS:
        raise ValueError(
            f"network.kernel_layout=gemm needs network.conv_impl in {', '.join(GEMM_LAYOUT_IMPLS)}, "
            f"got {net.conv_impl!r}"
        )
    if net.dtype not in ("float32", "bfloat16", "float16"):
        raise ValueError(f"network.dtype={net.dtype!r} is not one of float32, bfloat16, float16")
    if len(task.stages) > agent.max_tasks:
        raise ValueError(f"task {task.name!r} has {len(task.stages)} stages > agent.max_tasks={agent.max_tasks}")
    for key in ("num_envs", "steps_per_stage", "eval_every", "chunk_steps", "num_seeds"):
        if getattr(run, key) < 1:
            raise ValueError(f"run.{key} must be >= 1, got {getattr(run, key)}")
    if run.final_test_eps is not None and not 0.0 <= run.final_test_eps <= 1.0:
        raise ValueError(f"run.final_test_eps={run.final_test_eps} must be in [0, 1], or null (not run)")
    if run.stage_steps is not None:
        if len(run.stage_steps) != len(task.stages):
            raise ValueError(
                f"run.stage_steps={list(run.stage_steps)} has {len(run.stage_steps)} entries, but task "
                f"{task.name!r} has {len(task.stages)} stages ({', '.join(map(str, task.stages))}): give one "
                "per stage, or null for run.steps_per_stage in every stage"
            )
        for i, n in enumerate(run.stage_steps):
            if n < 1:
                raise ValueError(f"run.stage_steps[{i}] must be >= 1, got {n}")
    for key, what in (("goal_samples", "SF-RL's reward data D_R"), ("goal_transitions", "SF-RL's transitions D_T")):
        n = getattr(agent, key)
        if n < 0:
            raise ValueError(f"agent.{key} must be >= 0, got {n}")
        if n and agent.kind != "sf_rl":
            raise ValueError(
                f"agent.{key}={n} adds goal arrivals to {what}: it needs agent.kind=sf_rl (got kind={agent.kind!r})"
            )
    if agent.goal_transitions and agent.old_head_data == "own":
        raise ValueError(
            "agent.goal_transitions adds to the current task's D_T; with agent.old_head_data=own "
            "every head has its own task's batch: set one of them back (goal_transitions=0 or "
            "old_head_data=current)"
        )
    if agent.sf_q_weight < 0:
        raise ValueError(f"agent.sf_q_weight must be >= 0, got {agent.sf_q_weight}")
    if agent.kind == "sf_rl" and agent.sf_q_weight and not (agent.fused_update and agent.old_head_data == "current"):
        raise ValueError(
            f"agent.sf_q_weight={agent.sf_q_weight} is a term of SF-RL's fused update: it needs "
            f"agent.fused_update=true and agent.old_head_data=current "
            f"(got fused_update={agent.fused_update}, old_head_data={agent.old_head_data!r}); "
            "or set agent.sf_q_weight=0"
        )
    if agent.sf_target not in ("psi", "full"):
        raise ValueError(f"agent.sf_target={agent.sf_target!r} is not one of psi, full")
    if agent.phi_norm not in ("none", "l2"):
        raise ValueError(f"agent.phi_norm={agent.phi_norm!r} is not one of none, l2")
    if agent.old_head_data not in ("current", "own"):
        raise ValueError(f"agent.old_head_data={agent.old_head_data!r} is not one of current, own")
    if not 0.0 < agent.goal_ring_fraction <= 1.0:
        raise ValueError(f"agent.goal_ring_fraction={agent.goal_ring_fraction} must be in (0, 1]")
    if agent.replay_float_dtype not in ("float16", "float32"):
        raise ValueError(f"agent.replay_float_dtype={agent.replay_float_dtype!r} is not one of float16, float32")
    if agent.old_task_eq not in (0, 8, 9):
        raise ValueError(f"agent.old_task_eq={agent.old_task_eq!r} is not one of 0 (auto), 8, 9")
    if agent.adam_mu_dtype not in MU_DTYPES:
        raise ValueError(f"agent.adam_mu_dtype={agent.adam_mu_dtype!r} is not one of {', '.join(MU_DTYPES)}")
    check_mu_rounding(agent.adam_mu_rounding, agent.adam_mu_dtype)
    if agent.update_every < 1:
        raise ValueError(f"agent.update_every must be >= 1, got {agent.update_every}")
