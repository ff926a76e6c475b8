# A zenpref run on Kubernetes: a router Service, one pod per singleton role, a scalable actor
# Deployment. Put the run's config in the ConfigMap first:
#   zenpref config --preset quadruped-walk --method ours > config.json
#   kubectl create configmap zenpref-config --from-file=config.json
#   kubectl apply -f deploy/k8s/zenpref.yaml
#   kubectl scale deployment/zenpref-actor --replicas=16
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
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          ports: [{ containerPort: 7447 }]
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: zenpref-labels }
spec:
  accessModes: [ReadWriteOnce]
  resources: { requests: { storage: 5Gi } }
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
          args: ["learner", "--config", "/config/config.json", "--connect", "tcp/zenpref-router:7447"]
          volumeMounts: [{ name: config, mountPath: /config }]
          resources: { requests: { cpu: "4", memory: 16Gi } }
      volumes: [{ name: config, configMap: { name: zenpref-config } }]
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
          args: ["reward", "--config", "/config/config.json", "--run-dir", "/data", "--connect", "tcp/zenpref-router:7447"]
          volumeMounts: [{ name: config, mountPath: /config }, { name: labels, mountPath: /data }]
      volumes:
        - { name: config, configMap: { name: zenpref-config } }
        - { name: labels, persistentVolumeClaim: { claimName: zenpref-labels } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-oracle }
spec:
  replicas: 1
  selector: { matchLabels: { app: zenpref-oracle } }
  template:
    metadata: { labels: { app: zenpref-oracle } }
    spec:
      containers:
        - name: oracle
          image: zenpref:latest
          args: ["oracle", "--config", "/config/config.json", "--connect", "tcp/zenpref-router:7447"]
          volumeMounts: [{ name: config, mountPath: /config }]
      volumes: [{ name: config, configMap: { name: zenpref-config } }]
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
          args: ["actor", "--config", "/config/config.json", "--id", "evaluator", "--eval", "--connect", "tcp/zenpref-router:7447"]
          volumeMounts: [{ name: config, mountPath: /config }]
      volumes: [{ name: config, configMap: { name: zenpref-config } }]
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: zenpref-actor }
spec:
  replicas: 4
  selector: { matchLabels: { app: zenpref-actor } }
  template:
    metadata: { labels: { app: zenpref-actor } }
    spec:
      containers:
        - name: actor
          image: zenpref:latest
          # No --id: each pod names itself HOST-PID (the pod name is the host name).
          args: ["actor", "--config", "/config/config.json", "--connect", "tcp/zenpref-router:7447"]
          volumeMounts: [{ name: config, mountPath: /config }]
          resources: { requests: { cpu: "1", memory: 2Gi } }
      volumes: [{ name: config, configMap: { name: zenpref-config } }]
