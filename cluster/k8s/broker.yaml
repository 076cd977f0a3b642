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
          args: ["broker", "--config", "/etc/gallop/gallop.toml", "--config", "/etc/gallop/secure.toml", "--listen", "0.0.0.0:50051", "--registry", "/data/registry", "--metrics-listen", "0.0.0.0:9100"]
          env:
            - name: GALLOP_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          # kubelet's own gRPC probe speaks no TLS: `gallop health` over TLS (no token needed).
          readinessProbe:
            exec:
              command: ["/usr/local/bin/gallop", "health", "https://localhost:50051", "--config", "/etc/gallop/secure.toml"]
            periodSeconds: 5
            timeoutSeconds: 5
          livenessProbe:
            exec:
              command: ["/usr/local/bin/gallop", "health", "https://localhost:50051", "--config", "/etc/gallop/secure.toml"]
            timeoutSeconds: 5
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
            - name: credentials
              mountPath: /etc/gallop-secrets
              readOnly: true
            - name: registry
              mountPath: /data/registry
      volumes:
        - name: config
          configMap:
            name: gallop-config
        - name: credentials
          secret:
            secretName: gallop-credentials
            defaultMode: 0440
            items:
              - key: actor.token
                path: actor.token
              - key: learner.token
                path: learner.token
              - key: deploy.token
                path: deploy.token
              - key: admin.token
                path: admin.token
              - key: broker.pem
                path: broker.pem
              - key: broker.key
                path: broker.key
              - key: ca.pem
                path: ca.pem
  volumeClaimTemplates:
    - metadata:
        name: registry
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
