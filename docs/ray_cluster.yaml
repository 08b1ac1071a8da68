# An example Ray cluster for qlearn sweeps (Ray autoscaler format, AWS).
#
#   pip install 'qlearn[ray]' boto3
#   ray up docs/ray_cluster.yaml                    # start the head node (workers scale on demand)
#   ray exec docs/ray_cluster.yaml "cd ~/qlearn && ~/venv/bin/qlearn sweep \
#     examples/sweep_cartpole.yaml --backend ray --ray-address auto --out ~/sweeps/cartpole"
#   ray rsync-down docs/ray_cluster.yaml '~/sweeps/cartpole/' sweeps/cartpole   # the results
#   ray down docs/ray_cluster.yaml
#
# The process that runs `qlearn sweep` (the driver) writes every run folder and the table;
# the workers write nothing, so no shared file system is needed. Every node needs the same
# qlearn, JAX and Ray versions (setup_commands below). A trial asks for
# resources.num_cpus / num_gpus of the spec (or --num-cpus-per-trial / --num-gpus-per-trial);
# give GPU trials `num_gpus: 1` and use the gpu_worker node type.
#
# Another provider (GCP, Azure, Kubernetes via KubeRay, or machines you already have with
# `provider: {type: local, head_ip: ..., worker_ips: [...]}`) only changes `provider` and
# the node types: see https://docs.ray.io/en/latest/cluster/vms/references/ray-cluster-configuration.html

cluster_name: qlearn-sweep
max_workers: 8
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {}
    node_config:
      InstanceType: m6i.xlarge          # 4 vCPUs: the driver, plus a few trials
      ImageId: ami-REPLACE-ME             # an Ubuntu 22.04 AMI of your region
  cpu_worker:
    min_workers: 0
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: c6i.4xlarge         # 16 vCPUs: 16 one-CPU trials at once
      ImageId: ami-REPLACE-ME
  gpu_worker:
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config:
      InstanceType: g5.xlarge           # 1 NVIDIA A10G
      ImageId: ami-REPLACE-ME

head_node_type: head

file_mounts:
  "~/qlearn": "."                       # this checkout (run `ray up` from the repository root)

setup_commands:
  - sudo apt-get update -y && sudo apt-get install -y python3-venv
  - python3 -m venv ~/venv
  - ~/venv/bin/pip install -U pip
  - ~/venv/bin/pip install -e "$HOME/qlearn[ray]"
  # GPU nodes: also ~/venv/bin/pip install -U 'jax[cuda12]'
  - echo 'source ~/venv/bin/activate' >> ~/.bashrc

head_start_ray_commands:
  - ~/venv/bin/ray stop
  - ~/venv/bin/ray start --head --port=6379 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0

worker_start_ray_commands:
  - ~/venv/bin/ray stop
  - ~/venv/bin/ray start --address=$RAY_HEAD_IP:6379
