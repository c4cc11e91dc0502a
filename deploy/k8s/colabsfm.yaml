# colabsfm on Kubernetes: one replica with SQLite on a persistent volume.
# (Several replicas share one PostgreSQL database instead: colabsfm-replicas.yaml.)
# Create a key once the pod runs:
#   kubectl exec deploy/colabsfm -- colabsfm admin create-key TENANT --create-tenant
apiVersion: v1
kind: ConfigMap
metadata:
  name: colabsfm-config
data:
  colabsfm.toml: |
    listen = "0.0.0.0:50051"
    data_dir = "/var/lib/colabsfm"
    [jobs]
    workers = 2
    queue_capacity = 256
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: colabsfm-data
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: colabsfm
  labels: { app: colabsfm }
spec:
  replicas: 1
  strategy: { type: Recreate }   # SQLite: never two writers on the volume
  selector:
    matchLabels: { app: colabsfm }
  template:
    metadata:
      labels: { app: colabsfm }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "50051"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 40   # > jobs.shutdown_grace_s
      containers:
        - name: colabsfm
          image: colabsfm:latest
          args: ["serve"]
          env:
            - { name: COLABSFM_CONFIG, value: /etc/colabsfm/colabsfm.toml }
          ports:
            - { name: api, containerPort: 50051 }
          readinessProbe:
            httpGet: { path: /readyz, port: api }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /healthz, port: api }
            periodSeconds: 10
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { memory: 8Gi }
          volumeMounts:
            - { name: data, mountPath: /var/lib/colabsfm }
            - { name: config, mountPath: /etc/colabsfm }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: colabsfm-data }
        - name: config
          configMap: { name: colabsfm-config }
---
apiVersion: v1
kind: Service
metadata:
  name: colabsfm
spec:
  selector: { app: colabsfm }
  ports:
    - { name: api, port: 50051, targetPort: api, appProtocol: h2c }
