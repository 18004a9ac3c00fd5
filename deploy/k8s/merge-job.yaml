# Joins the shards of build-job.yaml into one database and verifies its checksums. Apply once the build
# Job is complete:  kubectl wait --for=condition=complete --timeout=24h job/geoloc-build && \
#                   kubectl apply -f deploy/k8s/merge-job.yaml
# Validated by deploy/k8s/validate.py and run on one machine by deploy/k8s/run_local.py; not yet run on
# a live cluster.
apiVersion: batch/v1
kind: Job
metadata:
  name: geoloc-merge
  labels:
    app.kubernetes.io/name: geoloc-merge
spec:
  completions: 1
  backoffLimit: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geoloc-merge
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: geoloc:latest
          command:
            - bash
            - -c
            - |
              set -euo pipefail
              shopt -s nullglob
              shards=(/data/area.db.shards/part-*.db)
              [ "${#shards[@]}" -eq "$GEOLOC_SHARD_COUNT" ] || { echo "found ${#shards[@]} shards, expected $GEOLOC_SHARD_COUNT" >&2; exit 2; }
              geoloc merge-db --out /data/area.db "${shards[@]}"
              geoloc db-info /data/area.db
          env:
            - name: GEOLOC_SHARD_COUNT
              value: "16"
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 3Gi
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: geoloc-build
