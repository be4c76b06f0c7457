"""The convolutions under the networks: ``conv`` (convolutions as GEMMs and implicit GEMMs, the
kernel layouts), ``implicit_gemm`` (the Pallas kernels: forward with bias, dx, dw) and
``implicit_chain`` (the decoder's block-form deconvolutions as one chain of kernels)."""
