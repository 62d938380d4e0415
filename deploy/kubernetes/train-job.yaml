# rr-train as a Kubernetes Job: one attempt of one rr-hub training job.
#
# rr-hub's Kubernetes executor (hub/src/executor/kubernetes.rs) renders this file and POSTs it
# to /apis/batch/v1/namespaces/<ns>/jobs. It is YAML written in YAML's JSON subset, with
# comments only on their own lines, so the hub reads it with a JSON parser and kubectl still
# reads it as YAML. `${NAME}` placeholders are filled in by the hub; the array element
# "${ARGS}" becomes rr-train's arguments (`fit --root ... --out ...`, the same command line the
# local executor runs). Placeholders: JOB_NAME, JOB_ID, ATTEMPT, NAMESPACE, IMAGE, CPU, MEMORY,
# DATA_CLAIM, DATA_MOUNT.
#
# backoffLimit is 0 because the hub retries (from the checkpoint in the artifact directory, up
# to its max_attempts), and each retry is a new Job named ...-a<attempt>. The finished Job and
# its pod stay for ttlSecondsAfterFinished (a day) for `kubectl logs`; the hub has copied the
# log into <jobs dir>/<job id>/log.txt by then. The image carries rr-train on its PATH, libtorch,
# and the converted EfficientNet-Lite0 trunk weights at RR_EFFICIENTNET_WEIGHTS (see README.md).
{
  "apiVersion": "batch/v1",
  "kind": "Job",
  "metadata": {
    "name": "${JOB_NAME}",
    "namespace": "${NAMESPACE}",
    "labels": {
      "app.kubernetes.io/name": "rr-train",
      "app.kubernetes.io/part-of": "roadrunner-fleet",
      "app.kubernetes.io/managed-by": "rr-hub",
      "roadrunner.fleet/job-id": "${JOB_ID}",
      "roadrunner.fleet/attempt": "${ATTEMPT}"
    }
  },
  "spec": {
    "backoffLimit": 0,
    "ttlSecondsAfterFinished": 86400,
    "template": {
      "metadata": {
        "labels": {
          "app.kubernetes.io/name": "rr-train",
          "app.kubernetes.io/part-of": "roadrunner-fleet",
          "roadrunner.fleet/job-id": "${JOB_ID}",
          "roadrunner.fleet/attempt": "${ATTEMPT}"
        }
      },
      "spec": {
        "restartPolicy": "Never",
        "securityContext": {
          "runAsNonRoot": true,
          "runAsUser": 1000,
          "fsGroup": 1000
        },
        "containers": [
          {
            "name": "rr-train",
            "image": "${IMAGE}",
            "command": ["rr-train"],
            "args": ["${ARGS}"],
            "env": [
              { "name": "RUST_LOG", "value": "info" },
              { "name": "RR_EFFICIENTNET_WEIGHTS", "value": "/opt/roadrunner/efficientnet-lite0.safetensors" }
            ],
            "resources": {
              "requests": { "cpu": "${CPU}", "memory": "${MEMORY}" },
              "limits": { "memory": "${MEMORY}" }
            },
            "volumeMounts": [
              { "name": "data", "mountPath": "${DATA_MOUNT}" }
            ]
          }
        ],
        "volumes": [
          { "name": "data", "persistentVolumeClaim": { "claimName": "${DATA_CLAIM}" } }
        ]
      }
    }
  }
}
