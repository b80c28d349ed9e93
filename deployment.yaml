# Prefect deployments of nvsgrasp. This file follows the prefect.yaml schema and is used with
#   prefect deploy --prefect-file deployment.yaml --all
# from the repository root (docs/flow.md has the whole laptop path: server, pool, deploy, worker, run).
# PROJECT_ROOT must be exported at deploy time (the Makefile does): the worker's flow-run process
# starts in that folder. If it is unset, `prefect deploy` still succeeds but stores the literal
# text, and runs then fail to find the folder (docs/flow.md, "The deployment").
name: nvsgrasp
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $PROJECT_ROOT }}"

deployments:
  # Named after the commands that run the same flows in-process (`nvsgrasp run`, `nvsgrasp sweep`), so
  # that the UI's deployment list tells them apart: nvs-grasp/run and nvs-grasp-sweep/sweep.
  - name: run
    description: >-
      The nvs-grasp pipeline on a laptop: a process work pool, the synthetic demo by default.
      Override parameters with -p, e.g. -p profile=smoke -p num_scenes=1.
    # A module path, not flows/nvs_grasp.py: Prefect loads a file path as a top-level module named
    # nvs_grasp, which Dask workers cannot import (docs/flow.md, The deployment).
    entrypoint: flows.nvs_grasp:nvs_grasp
    # The synthetic demo (README): 3 scenes of the built-in dataset, demo profile, ./artifacts.
    parameters:
      dataset: synthetic
      profile: demo
      num_scenes: 3
      artifacts: ./artifacts
    work_pool:
      name: local
      work_queue_name: default
      job_variables: {}
    schedules: []
  - name: sweep
    description: >-
      A sweep over M real views, N novel views and view strategies (docs/sweep.md), the demo grid on
      2 synthetic scenes by default. Override with -p, e.g. -p 'grid={"num_real": [3], "num_novel": [0, 8], "strategies": ["coverage"]}'.
    entrypoint: flows.sweep:nvs_grasp_sweep
    parameters:
      dataset: synthetic
      profile: demo
      num_scenes: 2
      grid: demo
      camera_move_s: 2.0
      branch: nms
      artifacts: ./artifacts
    work_pool:
      name: local
      work_queue_name: default
      job_variables: {}
    schedules: []
