# A zenpref run on Kubernetes under the secure profile: a router Service, one pod per
# singleton role, and one Deployment per actor. Certificates live in a Secret, never in the
# image, and each pod mounts only its own identity's files:
#   zenpref certs certs --host zenpref-router --actors 3     # actor-0 evaluates; actor-1, actor-2 act
#   mkdir secret && cp certs/* secret/ && rm secret/ca-key.pem  # the CA's key stays off the cluster
#   kubectl create secret generic zenpref-certs --from-file=secret/
#   zenpref config --preset quadruped-walk --method ours > config.json
#   kubectl create configmap zenpref-config --from-file=config.json
#   kubectl apply -f deploy/k8s/zenpref.yaml
# Every actor is its own identity (the router lets actor-i publish on traj/actor-i only), so
# actors are Deployments of their own, not replicas of one. Another actor:
# `zenpref certs add-actor actor-3 certs`, update the Secret, copy the zenpref-actor-2
# Deployment as zenpref-actor-3 (name, --id, items), apply, and
# `kubectl rollout restart deployment/zenpref-router` (deploy/README.md, Rotation).
# The learner, reward service and oracle checkpoint to a volume: a pod that restarts resumes.
apiVersion: v1
kind: Service
metadata: { name: zenpref-router }
spec:
  selector: { app: zenpref-router }
  ports: [{ name: zenoh, port: 7447, targetPort: 7447 }]
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-router }
spec:
  replicas: 1
  selector: { matchLabels: { app: zenpref-router } }
  template:
    metadata: { labels: { app: zenpref-router } }
    spec:
      containers:
        - name: router
          image: zenpref:latest
          args: ["router", "--listen", "tls/0.0.0.0:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }]
          ports: [{ containerPort: 7447 }]
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: router-cert.pem, path: router-cert.pem }, { key: router-key.pem, path: router-key.pem }, { key: router.password, path: router.password }, { key: credentials.txt, path: credentials.txt }] } }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: zenpref-learner-state }
spec:
  accessModes: [ReadWriteOnce]
  resources: { requests: { storage: 50Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-learner }
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector: { matchLabels: { app: zenpref-learner } }
  template:
    metadata: { labels: { app: zenpref-learner } }
    spec:
      containers:
        - name: learner
          image: zenpref:latest
          args: ["learner", "--config", "/config/config.json", "--run-dir", "/data", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }, { name: state, mountPath: /data }]
          resources: { requests: { cpu: "4", memory: 16Gi } }
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: learner-cert.pem, path: learner-cert.pem }, { key: learner-key.pem, path: learner-key.pem }, { key: learner.password, path: learner.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
        - { name: state, persistentVolumeClaim: { claimName: zenpref-learner-state } }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: zenpref-reward-state }
spec:
  accessModes: [ReadWriteOnce]
  resources: { requests: { storage: 5Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-reward }
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector: { matchLabels: { app: zenpref-reward } }
  template:
    metadata: { labels: { app: zenpref-reward } }
    spec:
      containers:
        - name: reward
          image: zenpref:latest
          args: ["reward", "--config", "/config/config.json", "--run-dir", "/data", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }, { name: state, mountPath: /data }]
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: reward-cert.pem, path: reward-cert.pem }, { key: reward-key.pem, path: reward-key.pem }, { key: reward.password, path: reward.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
        - { name: state, persistentVolumeClaim: { claimName: zenpref-reward-state } }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: zenpref-oracle-state }
spec:
  accessModes: [ReadWriteOnce]
  resources: { requests: { storage: 5Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-oracle }
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector: { matchLabels: { app: zenpref-oracle } }
  template:
    metadata: { labels: { app: zenpref-oracle } }
    spec:
      containers:
        - name: oracle
          image: zenpref:latest
          args: ["oracle", "--config", "/config/config.json", "--run-dir", "/data", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }, { name: state, mountPath: /data }]
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: oracle-cert.pem, path: oracle-cert.pem }, { key: oracle-key.pem, path: oracle-key.pem }, { key: oracle.password, path: oracle.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
        - { name: state, persistentVolumeClaim: { claimName: zenpref-oracle-state } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-evaluator }
spec:
  replicas: 1
  selector: { matchLabels: { app: zenpref-evaluator } }
  template:
    metadata: { labels: { app: zenpref-evaluator } }
    spec:
      containers:
        - name: evaluator
          image: zenpref:latest
          args: ["actor", "--config", "/config/config.json", "--id", "actor-0", "--eval", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }]
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: actor-0-cert.pem, path: actor-0-cert.pem }, { key: actor-0-key.pem, path: actor-0-key.pem }, { key: actor-0.password, path: actor-0.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-actor-1 }
spec:
  replicas: 1  # one pod per identity: a second replica would be the same actor twice
  selector: { matchLabels: { app: zenpref-actor-1 } }
  template:
    metadata: { labels: { app: zenpref-actor-1 } }
    spec:
      containers:
        - name: actor
          image: zenpref:latest
          args: ["actor", "--config", "/config/config.json", "--id", "actor-1", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }]
          resources: { requests: { cpu: "1", memory: 2Gi } }
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: actor-1-cert.pem, path: actor-1-cert.pem }, { key: actor-1-key.pem, path: actor-1-key.pem }, { key: actor-1.password, path: actor-1.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-actor-2 }
spec:
  replicas: 1  # one pod per identity: a second replica would be the same actor twice
  selector: { matchLabels: { app: zenpref-actor-2 } }
  template:
    metadata: { labels: { app: zenpref-actor-2 } }
    spec:
      containers:
        - name: actor
          image: zenpref:latest
          args: ["actor", "--config", "/config/config.json", "--id", "actor-2", "--connect", "tls/zenpref-router:7447", "--secure", "/certs"]
          volumeMounts: [{ name: certs, mountPath: /certs, readOnly: true }, { name: config, mountPath: /config }]
          resources: { requests: { cpu: "1", memory: 2Gi } }
      volumes:
        - { name: certs, secret: { secretName: zenpref-certs, defaultMode: 0400, items: [{ key: ca.pem, path: ca.pem }, { key: actor-2-cert.pem, path: actor-2-cert.pem }, { key: actor-2-key.pem, path: actor-2-key.pem }, { key: actor-2.password, path: actor-2.password }] } }
        - { name: config, configMap: { name: zenpref-config } }
