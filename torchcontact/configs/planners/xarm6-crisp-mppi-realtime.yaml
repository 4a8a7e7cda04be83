# xarm6-crisp-mppi for a 20 Hz loop on a CPU: the same planner with the MPPI step compiled (minutes of
# inductor compilation on the first call in a fresh process, seconds with a warm cache). On a 2-core
# CPU run it with one torch thread (OMP_NUM_THREADS=1): the re-plan thread takes the other core.
extends: xarm6-crisp-mppi.yaml
mppi:
  compile: true
