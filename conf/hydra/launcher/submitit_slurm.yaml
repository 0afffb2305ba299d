# SLURM via submitit: one job per sweep point. Set partition/time/CPUs on the command line, e.g.
#   python -m pipelines.train --multirun experiment=paper_table hydra/launcher=submitit_slurm \
#     hydra.launcher.partition=cpu hydra.launcher.timeout_min=60 hydra.launcher.cpus_per_task=1
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 120
cpus_per_task: 1
gpus_per_node: null
tasks_per_node: 1
mem_gb: 4
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0
additional_parameters: {}
array_parallelism: 256
setup: null
