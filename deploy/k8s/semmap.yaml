# semmap on Kubernetes: N replicas on a managed PostgreSQL (the Secret holds its URL), readiness on
# /api/v1/ready. Each pod advertises its own address (the pod IP): a replica that does not own a robot's map
# sends the robot there, so robots must reach pod IPs (in the cluster network, or through the headless Service
# below); browsers and operators use the ClusterIP Service or an Ingress with websocket support in front of it.
#   kubectl create secret generic semmap-db --from-literal=url=postgresql+psycopg://USER:PASSWORD@HOST/semmap
#   kubectl apply -f deploy/k8s/semmap.yaml
apiVersion: apps/v1
kind: Deployment
metadata:
  name: semmap
spec:
  replicas: 3
  selector:
    matchLabels: {app: semmap}
  template:
    metadata:
      labels: {app: semmap}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: semmap
          image: semmap:latest   # docker build -f deploy/Dockerfile -t semmap:latest .
          ports:
            - containerPort: 8000
          env:
            - name: POD_IP
              valueFrom: {fieldRef: {fieldPath: status.podIP}}
            - name: SEMMAP_ADVERTISE_URL
              value: http://$(POD_IP):8000
            - name: SEMMAP_DATABASE_URL
              valueFrom: {secretKeyRef: {name: semmap-db, key: url}}
            - name: SEMMAP_HOST
              value: 0.0.0.0
            - name: SEMMAP_LEASE_S
              value: "10"
            - name: SEMMAP_VIEWER
              value: "0"
          readinessProbe:
            httpGet: {path: /api/v1/ready, port: 8000}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /api/v1/health, port: 8000}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: semmap
spec:
  selector: {app: semmap}
  ports:
    - port: 80
      targetPort: 8000
---
apiVersion: v1
kind: Service
metadata:
  name: semmap-pods
spec:
  clusterIP: None   # headless: one DNS record per pod, for robots that reach replicas directly
  selector: {app: semmap}
  ports:
    - port: 8000
