# Example: the deploy agent on the robot's onboard computer joined to the cluster as a node
# labelled gallop.dev/robot=lite3. It follows the `promoted` tag on the broker and drives the
# Lite3 over the MotionSDK UDP protocol on the robot's own network (host networking: the
# robot sends its state to port 43897 of this machine). Adjust --robot to your robot's
# address. Without a cluster node on the robot, run `gallop deploy --broker URL` there.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: deploy-agent
  namespace: gallop
  labels:
    app.kubernetes.io/name: deploy-agent
    app.kubernetes.io/part-of: gallop
spec:
  replicas: 1
  # Never two agents driving one robot, not even during a rollout.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: deploy-agent
  template:
    metadata:
      labels:
        app.kubernetes.io/name: deploy-agent
        app.kubernetes.io/part-of: gallop
    spec:
      nodeSelector:
        gallop.dev/robot: lite3
      hostNetwork: true
      dnsPolicy: ClusterFirstWithHostNet
      # SIGTERM: damping, then control given back to the robot.
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The credential files are group-readable (0440) by this group.
        fsGroup: 10001
      containers:
        - name: deploy
          image: gallop
          args: ["deploy", "--broker", "https://broker.gallop.svc.cluster.local:50051", "--config", "/etc/gallop/secure.toml", "--tag", "promoted", "--robot", "192.168.1.120:43893", "--state-listen", "0.0.0.0:43897"]
          env:
            - name: GALLOP_LOG
              value: info
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              memory: 512Mi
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
            items:
              - key: secure.toml
                path: secure.toml
        - name: credentials
          secret:
            secretName: gallop-credentials
            defaultMode: 0440
            items:
              - key: deploy.token
                path: deploy.token
              - key: ca.pem
                path: ca.pem
              - key: signing.pub
                path: signing.pub
