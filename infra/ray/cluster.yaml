# A Ray cluster over a lab's own machines (no cloud account needed):
#   ray up infra/ray/cluster.yaml            # start head + workers over ssh
#   ray attach infra/ray/cluster.yaml        # a shell on the head
#   ray down infra/ray/cluster.yaml
# Every node must see the same raw/ and out/ folders at the same path (NFS,
# CephFS, …): stages read their inputs and commit their outputs there.
# Edit head_ip / worker_ips / ssh_user and the mount paths for your lab.
cluster_name: contactkit

provider:
  type: local
  head_ip: 192.0.2.10          # documentation address: replace with your head node
  worker_ips: [192.0.2.11, 192.0.2.12]

auth:
  ssh_user: robot
  # ssh_private_key: ~/.ssh/id_ed25519

min_workers: 2
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 30

# Same code and environment on every node: a checkout of contactkit at the
# same commit, installed with the distributed extra.
file_mounts:
  /opt/contactkit: .
setup_commands:
  - cd /opt/contactkit && make install EXTRAS=all
  - mountpoint -q /data || echo "warning: /data (shared raw/ and out/) is not mounted"

head_start_ray_commands:
  - ray stop
  - /opt/contactkit/.venv/bin/ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - /opt/contactkit/.venv/bin/ray start --address=$RAY_HEAD_IP:6379
