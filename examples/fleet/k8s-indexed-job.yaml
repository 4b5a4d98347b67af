# One Kubernetes Indexed Job per plan: pod N runs unit N (Kubernetes sets
# JOB_COMPLETION_INDEX, which `depthfill run --manifest` reads). Set `completions` to the unit
# count that `depthfill plan` prints; failed pods are retried up to backoffLimitPerIndex times,
# and a retried unit redoes only itself (complete units are skipped).
#
#   depthfill plan s3://fleet/logs/ --outputs s3://fleet/depthfill/ --out s3://fleet/depthfill/units.jsonl
#   kubectl apply -f k8s-indexed-job.yaml
#   depthfill report --manifest s3://fleet/depthfill/units.jsonl --markdown fleet.md
apiVersion: batch/v1
kind: Job
metadata:
  name: depthfill-fleet
spec:
  completionMode: Indexed
  completions: 120          # the plan's unit count
  parallelism: 16
  backoffLimitPerIndex: 3
  maxFailedIndexes: 10
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: depthfill
          image: registry.example.com/depthfill:0.1.0   # a build of this repository
          args: ["run", "--manifest", "s3://fleet/depthfill/units.jsonl"]
          env:
            - name: AWS_REGION
              value: eu-central-1
            - name: RUST_LOG
              value: depthfill=info
          envFrom:
            - secretRef:
                name: depthfill-s3   # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY (or use IRSA)
          resources:
            requests: {cpu: "4", memory: 4Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: scratch, mountPath: /tmp}   # staging of outputs before upload
      volumes:
        - name: scratch
          emptyDir: {sizeLimit: 50Gi}
