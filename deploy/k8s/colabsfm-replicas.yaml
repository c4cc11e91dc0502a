# colabsfm on Kubernetes with several replicas sharing one PostgreSQL database.
# Every replica takes uploads and API calls; the workers of all replicas claim from one job
# queue (FOR UPDATE SKIP LOCKED, leases), a job of a replica that dies is run by another once
# its lease (jobs.lease_s) expires, and replicas tell each other of graph changes over
# LISTEN/NOTIFY, so any replica's WatchGraph stream sees every change. Map geometry goes to an
# object folder on a ReadWriteMany volume that every replica mounts (storage.objects; NFS,
# CephFS, EFS, …); or set objects = "s3://BUCKET" with AWS_* variables from a Secret and drop
# the volume; or drop the [storage] lines and the volume to keep it in PostgreSQL.
#
# PostgreSQL is external: create the DSN secret first (the database must exist; the schema is
# migrated when the first replica starts):
#   kubectl create secret generic colabsfm-db \
#     --from-literal=url='postgres://colabsfm:PASSWORD@postgres.example:5432/colabsfm'
# Create a key once a pod runs:
#   kubectl exec deploy/colabsfm -- colabsfm admin create-key TENANT --create-tenant
# Backups: deploy/postgres/backup.sh (pg_dump) from any machine that reaches the database, then
# a copy of the object volume.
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
    lease_s = 30
    [storage]
    objects = "file:///var/lib/colabsfm-objects"
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: colabsfm-objects
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: colabsfm
  labels: { app: colabsfm }
spec:
  replicas: 3
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 1, maxSurge: 1 }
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
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: { app: colabsfm }
      containers:
        - name: colabsfm
          image: colabsfm:latest
          args: ["serve"]
          env:
            - { name: COLABSFM_CONFIG, value: /etc/colabsfm/colabsfm.toml }
            - name: COLABSFM_DATABASE_URL
              valueFrom:
                secretKeyRef: { name: colabsfm-db, key: url }
          ports:
            - { name: api, containerPort: 50051 }
          readinessProbe:          # fails while the database does not answer, and at shutdown
            httpGet: { path: /readyz, port: api }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /healthz, port: api }
            periodSeconds: 10
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { memory: 8Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: scratch, mountPath: /var/lib/colabsfm }   # nothing durable is kept here
            - { name: config, mountPath: /etc/colabsfm }
            - { name: tmp, mountPath: /tmp }
            - { name: objects, mountPath: /var/lib/colabsfm-objects }
      volumes:
        - name: objects
          persistentVolumeClaim: { claimName: colabsfm-objects }
        - name: scratch
          emptyDir: {}
        - name: tmp
          emptyDir: {}
        - name: config
          configMap: { name: colabsfm-config }
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: colabsfm
spec:
  minAvailable: 2
  selector:
    matchLabels: { app: colabsfm }
---
apiVersion: v1
kind: Service
metadata:
  name: colabsfm
spec:
  selector: { app: colabsfm }
  ports:
    - { name: api, port: 50051, targetPort: api, appProtocol: h2c }
