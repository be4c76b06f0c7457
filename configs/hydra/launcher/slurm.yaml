# hydra/launcher=slurm: one Slurm job per job of a -m sweep (submitit; docs/TRAINING.md, "Sweeps").
#   python -m sfjax.train -m hydra/launcher=slurm task=map3 agent=sf_rl seed=0,4 run.num_seeds=4 \
#       sweep.agent.lr=[1e-5,2.5e-5,5e-5] resume=auto hydra.launcher.partition=gpu
# Each job is one program of its members (sweep.agent lists x run.num_seeds); -m over
# sweep.agent.lr=[1e-5,2e-5],[5e-5,1e-4] gives one job per group of members. Preemption and the
# time limit: Slurm sends SIGTERM (preemption's GraceTime; --signal=TERM@120 before the limit), the
# run writes its checkpoint at the end of its chunk and stops, sfjax.train requeues the job
# (scontrol requeue, at most max_num_timeout times) and the requeued job continues the run with
# resume=auto (required: without it the job is not requeued).
defaults:
  - submitit_slurm
  - _self_

timeout_min: 240
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
max_num_timeout: 20           # requeues after preemption / the time limit
additional_parameters:
  requeue: true               # sbatch --requeue: a preempted job goes back to the queue
  signal: TERM@120            # SIGTERM (not submitit's USR2) 120 s before the time limit
