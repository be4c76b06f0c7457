# @package _global_
# preset=gpu_fast: the SF-RL update's fastest form on a GPU, 1.40x the default's at 32 vmapped seeds
# on one H100 (3,033 against 2,159 updates/s, `python -m sfjax.bench train --maze map3 --seeds 32
# --variants bfloat16-matmul+cast,bfloat16-chain-gemm+mu16+sr`, docs/results/bench.json), and it
# learns as the default: Map3 SF-RL over 24 seeds a side, 613 against 625 of 1,200 final successes
# (Welch's t -0.2), the same mean test success rate at 150,000 steps (0.49)
# (docs/notes/chain_kernels_learning.md).
# The same network and parameters as the default (the decoder's kernels stored in their GEMM's
# order, layers.taps_to_hwio / blocks_to_hwio map them back); only how the layers and Adam's first
# moment compute:
# - network.conv_impl=chain: φ's convolutions and the decoder's deconvolutions as implicit GEMMs
#   (Pallas kernels; on a CPU the same math as XLA's reference form, no faster), the decoder's
#   block-form layers as one chain of kernels (kernels/implicit_chain.py);
# - network.kernel_layout=gemm: the deconvolution kernels kept in the order those GEMMs read them;
# - agent.adam_mu_dtype=bfloat16 with agent.adam_mu_rounding=stochastic: Adam's μ stored in bf16,
#   rounded up or down at random without bias. Rounded to nearest, a slowly moving μ rounds back
#   to itself and ω's updates drift from float32's (1.7x further after 50 updates on an H100);
#   stochastically they stay as close as the default's (scripts/update_error.py of commit df03f4a).
# Measured for SF-RL; DQN and the supervised learner get the same kernels in φ, untimed there.
network:
  conv_impl: chain
  kernel_layout: gemm
agent:
  adam_mu_dtype: bfloat16
  adam_mu_rounding: stochastic
