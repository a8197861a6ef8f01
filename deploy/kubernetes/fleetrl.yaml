# kubectl create secret generic fleetrl --from-literal=token=...
# kubectl apply -f deploy/kubernetes/fleetrl.yaml
apiVersion: v1
kind: ConfigMap
metadata:
  name: fleetrl
data:
  fleetrl.toml: |
    listen = "0.0.0.0:8080"
    model = "/opt/fleetrl/models/policy.onnx"
    clock = "wall"
    max_fraction = 1.0
    audit_log = "/var/lib/fleetrl/audit.jsonl"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fleetrl
  labels: {app: fleetrl}
spec:
  # One replica: intervals and the outbox are per process (two would advise twice, under the
  # same idempotency keys, which the dispatcher would deduplicate).
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: fleetrl}
  template:
    metadata:
      labels: {app: fleetrl}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 65532}
      containers:
        - name: fleetrl
          image: fleetrl:latest
          args: ["serve", "--config", "/etc/fleetrl/fleetrl.toml", "--log-json"]
          ports: [{name: http, containerPort: 8080}]
          env:
            - name: FLEETRL_TOKEN
              valueFrom: {secretKeyRef: {name: fleetrl, key: token}}
            - name: FLEETRL_DISPATCHER
              value: http://dispatcher.default.svc:9000/rebalancing
          volumeMounts:
            - {name: config, mountPath: /etc/fleetrl}
            - {name: audit, mountPath: /var/lib/fleetrl}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {memory: 256Mi}
      volumes:
        - name: config
          configMap: {name: fleetrl}
        - name: audit
          persistentVolumeClaim: {claimName: fleetrl-audit}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: fleetrl-audit
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: fleetrl
  labels: {app: fleetrl}
spec:
  selector: {app: fleetrl}
  ports: [{name: http, port: 8080, targetPort: http}]
