# KubeRay RayJob: multi-baseline view generation over a stereo dataset on GPU workers.
#   kubectl apply -f deploy/kuberay/rayjob-generate.yaml
#   kubectl logs -f job/dms-generate          # the submitter's log: progress and the summary line
#   kubectl get rayjob dms-generate           # JOB STATUS: SUCCEEDED / FAILED
# Needs the KubeRay operator (v1.1+) and a PersistentVolumeClaim "dms-data" holding
#   /mnt/data/shards/<dataset>   stereo shards (jobs/make_shards.py)
#   /mnt/data/models/<model>     a DMS checkpoint folder (jobs/train_generator.py output)
# Outputs go to /mnt/data/views/<dataset>; re-applying resumes (written samples are skipped).
# Security: Ray token auth (authOptions below: KubeRay keeps the token in a Secret and sets
#   RAY_AUTH_MODE / RAY_AUTH_TOKEN on every pod and the submitter); the head Service is ClusterIP
#   (dashboard and jobs API reachable inside the cluster only, with the token; from a laptop:
#   kubectl port-forward svc/<cluster>-head-svc 8265:8265); no Ingress. MLflow
#   (deploy/mlflow/mlflow-server.yaml) needs a login: the Secret "mlflow-client" (username,
#   password; deploy/mlflow/README.md) becomes MLFLOW_TRACKING_USERNAME / _PASSWORD.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: dms-generate
spec:
  entrypoint: >-
    python jobs/generate.py
    --input /mnt/data/shards/kitti2015
    --output /mnt/data/views/kitti2015
    --model /mnt/data/models/dms-sd2-kitti
    --views ll,rr,c --steps 32 --seed 0 --strict
    --tracking-uri http://mlflow.dms.svc.cluster.local:5000
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    # Ray 2.61 turns token authentication on for every cluster; KubeRay (v1.5.1+) creates the
    # token Secret and sets RAY_AUTH_MODE / RAY_AUTH_TOKEN on all pods and the submitter.
    authOptions:
      mode: token
    headGroupSpec:
      serviceType: ClusterIP  # never LoadBalancer / NodePort: the jobs API runs any code
      enableIngress: false
      rayStartParams:
        dashboard-host: "0.0.0.0"  # the pod's address, for the ClusterIP Service and the submitter
        num-gpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: dms-ray:0.1.0
              workingDir: /home/ray/dms-ray
              env: &mlflow-login
                - name: MLFLOW_TRACKING_USERNAME
                  valueFrom: {secretKeyRef: {name: mlflow-client, key: username}}
                - name: MLFLOW_TRACKING_PASSWORD
                  valueFrom: {secretKeyRef: {name: mlflow-client, key: password}}
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: data, mountPath: /mnt/data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: dms-data}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 4
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: dms-ray:0.1.0
                workingDir: /home/ray/dms-ray
                env: *mlflow-login
                resources:
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: data, mountPath: /mnt/data}
            volumes:
              - name: data
                persistentVolumeClaim: {claimName: dms-data}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
