# One database build as a Kubernetes Indexed Job: one pod per shard (JOB_COMPLETION_INDEX is the shard
# index, `geoloc build-db --shard auto`), all writing their own part-<index>.db onto one ReadWriteMany
# volume. Apply codebook-job.yaml first and this once it is complete (every pod reads its codebook with
# --codebook; without the file a pod fails with exit 2), then merge-job.yaml. Validated by
# deploy/k8s/validate.py (field names against the Kubernetes API models, and the rules below) and run on
# one machine by deploy/k8s/run_local.py; not yet run on a live cluster.
#
# Set the shard count in three places that validate.py checks agree: completions, parallelism (at most
# completions) and GEOLOC_SHARD_COUNT. `geoloc build-db --config area.toml --plan --cpus-per-task 4`
# recommends the count and the memory request.
apiVersion: batch/v1
kind: Job
metadata:
  name: geoloc-build
  labels:
    app.kubernetes.io/name: geoloc-build
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  # Retries per shard: a transient I/O error (exit 75) or a crash is retried up to 3 times per index
  # without touching the other indexes; every retry resumes from that shard's checkpoints.
  backoffLimitPerIndex: 3
  podFailurePolicy:
    rules:
      # Exit 2 is bad input (config, map, models): retrying will not help, fail this index now.
      - action: FailIndex
        onExitCodes:
          containerName: build
          operator: In
          values: [2]
      # Preemption or eviction (SIGTERM; the build stops at a checkpoint, exit 143): not counted.
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geoloc-build
    spec:
      restartPolicy: Never
      # SIGTERM first: the builder finishes its current checkpoint (seconds) and exits 143.
      terminationGracePeriodSeconds: 120
      containers:
        - name: build
          image: geoloc:latest
          command:
            - geoloc
            - build-db
            - --config
            - /config/area.toml
            - --out
            - /data/area.db.shards/part-{index}.db
            - --shard
            - auto
            - --resume
            - --codebook
            - /data/area.db.shards/codebook.bin
          env:
            - name: GEOLOC_SHARD_COUNT
              value: "16"
            - name: RAYON_NUM_THREADS
              value: "4"
          resources:
            requests:
              cpu: "4"
              memory: 2Gi
            limits:
              memory: 3Gi
          volumeMounts:
            - name: data
              mountPath: /data
            - name: config
              mountPath: /config
              readOnly: true
      volumes:
        # The maps (ortho, DSM) and the shard outputs: area.toml names the maps by absolute paths
        # under /data (e.g. /data/maps/ortho.tif).
        - name: data
          persistentVolumeClaim:
            claimName: geoloc-build
        - name: config
          configMap:
            name: geoloc-area
