# Actors: stateless, as many as the cluster has cores for (one rollout thread each, plus
# tract's inference). Each pod start draws a fresh seed and actor id.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  namespace: gallop
  labels:
    app.kubernetes.io/name: actor
    app.kubernetes.io/part-of: gallop
spec:
  replicas: 8
  selector:
    matchLabels:
      app.kubernetes.io/name: actor
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: actor
        app.kubernetes.io/part-of: gallop
    spec:
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The credential files are group-readable (0440) by this group.
        fsGroup: 10001
      containers:
        - name: actor
          image: gallop
          args: ["actor", "--broker", "https://broker:50051", "--config", "/etc/gallop/gallop.toml", "--config", "/etc/gallop/secure.toml", "--metrics-listen", "0.0.0.0:9100"]
          ports:
            - name: metrics
              containerPort: 9100
          env:
            - name: GALLOP_LOG
              value: info
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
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
              - key: ca.pem
                path: ca.pem
              - key: signing.pub
                path: signing.pub
