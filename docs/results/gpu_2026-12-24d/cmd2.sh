# Device command 2 (the same warm H200): waits for the run (it ended 445 s in) and packs it.
scripts/gpu_wait.sh 580 map3_to_map4_600k; echo wait_rc=$?
grep -E "env step|compile|stage" multirun/gpu/map3_to_map4_600k/sf_rl_transfer.log | tail -12
