# A whole zenpref run on one Docker host, every role its own container, around one router,
# under the secure profile (mutual TLS, passwords, the router's access control).
#   zenpref certs deploy/certs --host router        # once; the secrets stay outside the image
#   zenpref config --preset quadruped-walk > deploy/config.json
#   docker compose -f deploy/docker-compose.yml up --scale actor=4
# Each service gets only its own identity's files (as Compose secrets, in /run/secrets).
# labels.sqlite and every role's checkpoints land in the `run` volume, so a restarted
# container goes on from where it stood.
name: zenpref
x-role: &role
  image: zenpref
  restart: on-failure
  depends_on: [router]
services:
  router:
    image: zenpref
    build: { context: .., dockerfile: deploy/Dockerfile }
    restart: on-failure
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--secure", "/run/secrets"]
    ports: ["7447:7447"]
    secrets: [ca.pem, credentials.txt, router-cert.pem, router-key.pem, router.password]
  learner:
    <<: *role
    command: ["learner", "--config", "/config/config.json", "--run-dir", "/data",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro", "run:/data"]
    secrets: [ca.pem, learner-cert.pem, learner-key.pem, learner.password]
  reward:
    <<: *role
    command: ["reward", "--config", "/config/config.json", "--run-dir", "/data",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro", "run:/data"]
    secrets: [ca.pem, reward-cert.pem, reward-key.pem, reward.password]
  oracle:
    <<: *role
    command: ["oracle", "--config", "/config/config.json", "--run-dir", "/data",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro", "run:/data"]
    secrets: [ca.pem, oracle-cert.pem, oracle-key.pem, oracle.password]
  evaluator:
    <<: *role
    command: ["actor", "--config", "/config/config.json", "--id", "evaluator", "--eval", "--run-dir", "/data",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro", "run:/data"]
    secrets: [ca.pem, actor-cert.pem, actor-key.pem, actor.password]
  actor:
    <<: *role
    # No --id: each replica names itself HOST-PID, unique per container.
    command: ["actor", "--config", "/config/config.json", "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro"]
    secrets: [ca.pem, actor-cert.pem, actor-key.pem, actor.password]
volumes:
  run: {}
secrets:
  ca.pem: { file: ./certs/ca.pem }
  credentials.txt: { file: ./certs/credentials.txt }
  router-cert.pem: { file: ./certs/router-cert.pem }
  router-key.pem: { file: ./certs/router-key.pem }
  router.password: { file: ./certs/router.password }
  learner-cert.pem: { file: ./certs/learner-cert.pem }
  learner-key.pem: { file: ./certs/learner-key.pem }
  learner.password: { file: ./certs/learner.password }
  reward-cert.pem: { file: ./certs/reward-cert.pem }
  reward-key.pem: { file: ./certs/reward-key.pem }
  reward.password: { file: ./certs/reward.password }
  oracle-cert.pem: { file: ./certs/oracle-cert.pem }
  oracle-key.pem: { file: ./certs/oracle-key.pem }
  oracle.password: { file: ./certs/oracle.password }
  actor-cert.pem: { file: ./certs/actor-cert.pem }
  actor-key.pem: { file: ./certs/actor-key.pem }
  actor.password: { file: ./certs/actor.password }
