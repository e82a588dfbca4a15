# MLflow tracking server for the cluster, with MLflow's basic-auth app (see README.md; the image
# needs mlflow[auth], which deploy/Dockerfile installs):
#   kubectl create namespace dms
#   kubectl -n dms create secret generic mlflow-auth --from-literal=admin_password="$(openssl rand -hex 24)" \
#     --from-literal=flask_secret_key="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/mlflow/mlflow-server.yaml
# then create the jobs' user and its Secret "mlflow-client" (README.md). The admin password lives
# only in the Secret; the Service is ClusterIP (in-cluster only): from a laptop use
#   kubectl -n dms port-forward svc/mlflow 5000:5000   # http://localhost:5000
apiVersion: v1
kind: Namespace
metadata: {name: dms}
---
apiVersion: v1
kind: ConfigMap
metadata: {name: mlflow-auth-config, namespace: dms}
data:
  # no password here: the admin is created from MLFLOW_AUTH_ADMIN_PASSWORD (the Secret) on the
  # first start; users and permissions live in basic_auth.db on the PVC
  basic_auth.ini: |
    [mlflow]
    default_permission = READ
    database_uri = sqlite:////mnt/mlflow/basic_auth.db
    admin_username = admin
    authorization_function = mlflow.server.auth:authenticate_request_basic_auth
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: mlflow, namespace: dms}
spec:
  replicas: 1
  selector: {matchLabels: {app: mlflow}}
  template:
    metadata: {labels: {app: mlflow}}
    spec:
      containers:
        - name: mlflow
          image: dms-ray:0.1.0
          # 0.0.0.0 inside the pod (the Service must reach it) only with the basic-auth app
          command: ["mlflow", "server", "--app-name", "basic-auth", "--host", "0.0.0.0", "--port", "5000",
                    "--backend-store-uri", "sqlite:////mnt/mlflow/mlflow.db",
                    "--artifacts-destination", "/mnt/mlflow/mlartifacts",
                    "--allowed-hosts", "mlflow.dms.svc.cluster.local:5000,mlflow.dms.svc:5000,mlflow:5000,localhost:*,127.0.0.1:*"]
          env:
            - {name: MLFLOW_AUTH_CONFIG_PATH, value: /etc/mlflow/basic_auth.ini}
            - name: MLFLOW_AUTH_ADMIN_PASSWORD  # >= 12 characters
              valueFrom: {secretKeyRef: {name: mlflow-auth, key: admin_password}}
            - name: MLFLOW_FLASK_SERVER_SECRET_KEY  # CSRF key of the auth app
              valueFrom: {secretKeyRef: {name: mlflow-auth, key: flask_secret_key}}
          ports: [{containerPort: 5000}]
          volumeMounts:
            - {name: store, mountPath: /mnt/mlflow}
            - {name: auth-config, mountPath: /etc/mlflow, readOnly: true}
      volumes:
        - name: store
          persistentVolumeClaim: {claimName: mlflow-store}
        - name: auth-config
          configMap: {name: mlflow-auth-config}
---
apiVersion: v1
kind: Service
metadata: {name: mlflow, namespace: dms}
spec:
  type: ClusterIP  # in-cluster only; never LoadBalancer / NodePort without TLS in front
  selector: {app: mlflow}
  ports: [{port: 5000, targetPort: 5000}]
