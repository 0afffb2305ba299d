# submitit on this machine (same code path as SLURM, local processes).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 120
cpus_per_task: 1
gpus_per_node: null
tasks_per_node: 1
mem_gb: 4
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
