# A whole zenpref run on one Docker host, every role its own container, around one router.
#   docker compose -f deploy/docker-compose.yml up --scale actor=4
# The run's config is deploy/config.json (make it with `zenpref config --preset ... > deploy/config.json`);
# labels.sqlite and the reward service's files land in the `labels` volume.
name: zenpref
services:
  router:
    image: zenpref
    build: { context: .., dockerfile: deploy/Dockerfile }
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  learner:
    image: zenpref
    command: ["learner", "--config", "/config/config.json", "--connect", "tcp/router:7447"]
    volumes: ["./config.json:/config/config.json:ro"]
    depends_on: [router]
  reward:
    image: zenpref
    command: ["reward", "--config", "/config/config.json", "--run-dir", "/data", "--connect", "tcp/router:7447"]
    volumes: ["./config.json:/config/config.json:ro", "labels:/data"]
    depends_on: [router]
  oracle:
    image: zenpref
    command: ["oracle", "--config", "/config/config.json", "--connect", "tcp/router:7447"]
    volumes: ["./config.json:/config/config.json:ro"]
    depends_on: [router]
  evaluator:
    image: zenpref
    command: ["actor", "--config", "/config/config.json", "--id", "evaluator", "--eval", "--connect", "tcp/router:7447"]
    volumes: ["./config.json:/config/config.json:ro"]
    depends_on: [router]
  actor:
    image: zenpref
    # No --id: each replica names itself HOST-PID, unique per container.
    command: ["actor", "--config", "/config/config.json", "--connect", "tcp/router:7447"]
    volumes: ["./config.json:/config/config.json:ro"]
    depends_on: [router]
volumes:
  labels: {}
