# The broker: one replica with its registry on a persistent volume, behind the `broker`
# Service (gRPC on 50051: Trajectories, PolicyFetch, grpc.health.v1, reflection).
apiVersion: v1
kind: Service
metadata:
  name: broker
  namespace: gallop
  labels:
    app.kubernetes.io/name: broker
    app.kubernetes.io/part-of: gallop
spec:
  selector:
    app.kubernetes.io/name: broker
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: broker
  namespace: gallop
  labels:
    app.kubernetes.io/name: broker
    app.kubernetes.io/part-of: gallop
spec:
  serviceName: broker
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: broker
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: broker
        app.kubernetes.io/part-of: gallop
    spec:
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: broker
          image: gallop
          args: ["broker", "--config", "/etc/gallop/gallop.toml", "--listen", "0.0.0.0:50051", "--registry", "/data/registry", "--metrics-listen", "0.0.0.0:9100"]
          env:
            - name: GALLOP_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/gallop
              readOnly: true
            - name: registry
              mountPath: /data/registry
      volumes:
        - name: config
          configMap:
            name: gallop-config
  volumeClaimTemplates:
    - metadata:
        name: registry
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
