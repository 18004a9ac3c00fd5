# The area's VLAD codebook, trained once before the shards (`geoloc build-db --codebook-only`): every pod
# of build-job.yaml reads it with --codebook instead of rendering the 96 sample views and running k-means
# itself. A codebook of another config, map, models or grid is refused by the shards (exit 2). Apply it
# first, then the build Job once it is complete (Kubernetes Jobs have no dependencies of their own):
#   kubectl apply -f deploy/k8s/codebook-job.yaml
#   kubectl wait --for=condition=complete --timeout=2h job/geoloc-codebook
#   kubectl apply -f deploy/k8s/build-job.yaml
# The three manifests are checked together by deploy/k8s/validate.py, and their commands run on one
# machine by deploy/k8s/run_local.py; not yet run on a live cluster.
apiVersion: batch/v1
kind: Job
metadata:
  name: geoloc-codebook
  labels:
    app.kubernetes.io/name: geoloc-codebook
spec:
  completions: 1
  backoffLimit: 3
  podFailurePolicy:
    rules:
      # Exit 2 is bad input (config, map, models): retrying will not help, fail the Job now.
      - action: FailJob
        onExitCodes:
          containerName: codebook
          operator: In
          values: [2]
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geoloc-codebook
    spec:
      restartPolicy: Never
      containers:
        - name: codebook
          image: geoloc:latest
          command:
            - geoloc
            - build-db
            - --config
            - /config/area.toml
            - --codebook-only
            - --out
            - /data/area.db.shards/codebook.bin
          env:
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
        - name: data
          persistentVolumeClaim:
            claimName: geoloc-build
        - name: config
          configMap:
            name: geoloc-area
