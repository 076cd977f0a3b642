# The learner: one replica, its run folder (checkpoints, snapshots, metrics.jsonl) on a
# persistent volume; a restarted pod resumes from its latest checkpoint (--auto-resume).
# It serves no port of its own: it dials the broker.
apiVersion: v1
kind: Service
metadata:
  name: learner
  namespace: gallop
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: gallop
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: learner
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: gallop
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: gallop
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: learner
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: learner
        app.kubernetes.io/part-of: gallop
    spec:
      # SIGTERM: the learner finishes its update and writes a checkpoint.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: learner
          image: gallop
          args: ["learner", "--broker", "https://broker:50051", "--config", "/etc/gallop/gallop.toml", "--config", "/etc/gallop/secure.toml", "--run-dir", "/data/run", "--auto-resume", "--metrics-listen", "0.0.0.0:9100"]
          ports:
            - name: metrics
              containerPort: 9100
          env:
            - name: GALLOP_LOG
              value: info
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/gallop
              readOnly: true
            - name: credentials
              mountPath: /etc/gallop-secrets
              readOnly: true
            - name: run
              mountPath: /data/run
      volumes:
        - name: config
          configMap:
            name: gallop-config
        - name: credentials
          secret:
            secretName: gallop-credentials
            defaultMode: 0440
            items:
              - key: learner.token
                path: learner.token
              - key: ca.pem
                path: ca.pem
              - key: signing.key
                path: signing.key
              - key: signing.pub
                path: signing.pub
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
