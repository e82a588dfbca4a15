# `ray up` cluster file for a single cloud/on-prem GPU cluster (local provider: list your hosts).
#   export RAY_AUTH_TOKEN_PATH=~/.config/dms-ray/ray-token   # the token (see "Token" below)
#   ray up deploy/ray-cluster.yaml
#   ray dashboard deploy/ray-cluster.yaml &                  # SSH tunnel: localhost:8265 -> head
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- python jobs/generate.py ...
#   ray down deploy/ray-cluster.yaml
#
# Token: Ray token authentication on every node (auth_mode: token sets RAY_AUTH_MODE=token in
#   every node's start commands). `ray up` ships the token of the machine it runs on to
#   ~/.ray/auth_token on the head, which hands it to the workers: $RAY_AUTH_TOKEN, else the file
#   $RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token (created when missing). Never put the token in
#   this file or in git; keep it in a secret file only you can read:
#     mkdir -p ~/.config/dms-ray && (umask 077; openssl rand -hex 32 > ~/.config/dms-ray/ray-token)
#   Every client (ray job submit, ray status, a driver outside the cluster) needs the same token:
#   export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=~/.config/dms-ray/ray-token.
# Dashboard: the dashboard and jobs API (port 8265) listen on the head's loopback only; reach
#   them through SSH (`ray dashboard` above, or ssh -L 8265:127.0.0.1:8265 ubuntu@HEAD_HOST).
#   For submissions from the private network, bind the head's private address instead
#   (--dashboard-host=<private IP>), never 0.0.0.0 on a host with a public interface.
# Network: the Ray ports (6379 GCS, node manager, object store, workers) must be open between
#   the cluster's hosts only (firewall / security group on the private subnet).
cluster_name: dms-ray
auth_mode: token
provider:
  type: local
  head_ip: HEAD_HOST
  worker_ips: [WORKER_HOST_1, WORKER_HOST_2]
auth:
  ssh_user: ubuntu
docker:
  image: dms-ray:0.1.0
  container_name: dms-ray
  run_options: ["--gpus all", "-v /mnt/data:/mnt/data"]
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
