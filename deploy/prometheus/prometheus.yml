# Prometheus for the docker-compose deployment (profile "monitoring").
# The server is one static target; the workers are found through Docker's DNS:
# the service name `worker` resolves to every replica's address (on a swarm,
# use `tasks.worker`), re-resolved every refresh_interval, so scaled or
# restarted workers are picked up on their own.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

scrape_configs:
  - job_name: rlps-server
    static_configs:
      - targets: ["parameter-server:9100"]
        labels:
          role: server

  - job_name: rlps-worker
    dns_sd_configs:
      - names: ["worker"]
        type: A
        port: 9100
        refresh_interval: 5s
    relabel_configs:
      - target_label: role
        replacement: worker
