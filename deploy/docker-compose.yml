# A whole zenpref run on one Docker host, every role its own container, around one router,
# under the secure profile (mutual TLS, passwords, the router's access control).
#   zenpref certs deploy/certs --host router --actors 3   # once; the secrets stay outside the image
#   zenpref config --preset quadruped-walk > deploy/config.json
#   docker compose -f deploy/docker-compose.yml up
# Each service gets only its own identity's files (as Compose secrets, in /run/secrets), and
# each actor is its own identity: the router lets actor-i publish on traj/actor-i only. So
# actors are services of their own (actor-0 is the evaluator), not replicas of one: a replica
# would share one identity. Another actor: `zenpref certs add-actor actor-3 deploy/certs`,
# copy the actor-2 service and its three secrets as actor-3, then
# `docker compose up -d actor-3 && docker compose restart router` (deploy/README.md, Rotation).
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
    command: ["actor", "--config", "/config/config.json", "--id", "actor-0", "--eval", "--run-dir", "/data",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro", "run:/data"]
    secrets: [ca.pem, actor-0-cert.pem, actor-0-key.pem, actor-0.password]
  actor-1:
    <<: *role
    command: ["actor", "--config", "/config/config.json", "--id", "actor-1",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro"]
    secrets: [ca.pem, actor-1-cert.pem, actor-1-key.pem, actor-1.password]
  actor-2:
    <<: *role
    command: ["actor", "--config", "/config/config.json", "--id", "actor-2",
              "--connect", "tls/router:7447", "--secure", "/run/secrets"]
    volumes: ["./config.json:/config/config.json:ro"]
    secrets: [ca.pem, actor-2-cert.pem, actor-2-key.pem, actor-2.password]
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
  actor-0-cert.pem: { file: ./certs/actor-0-cert.pem }
  actor-0-key.pem: { file: ./certs/actor-0-key.pem }
  actor-0.password: { file: ./certs/actor-0.password }
  actor-1-cert.pem: { file: ./certs/actor-1-cert.pem }
  actor-1-key.pem: { file: ./certs/actor-1-key.pem }
  actor-1.password: { file: ./certs/actor-1.password }
  actor-2-cert.pem: { file: ./certs/actor-2-cert.pem }
  actor-2-key.pem: { file: ./certs/actor-2-key.pem }
  actor-2.password: { file: ./certs/actor-2.password }
