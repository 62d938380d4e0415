# What rr-hub's Kubernetes executor needs, and nothing more, in the namespace its training Jobs
# run in: create, follow and delete Jobs; find a Job's pod and read its log.
# Apply with `kubectl apply -n <namespace> -f rbac.yaml` (edit the namespace below first), and
# run rr-hub with `serviceAccountName: rr-hub`.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: rr-hub
  namespace: roadrunner-fleet
  labels:
    app.kubernetes.io/name: rr-hub
    app.kubernetes.io/part-of: roadrunner-fleet
---
apiVersion: rbac.authorization.k8s.io/v1
kind: Role
metadata:
  name: rr-hub-training
  namespace: roadrunner-fleet
  labels:
    app.kubernetes.io/name: rr-hub
    app.kubernetes.io/part-of: roadrunner-fleet
rules:
  # POST .../jobs, GET .../jobs/{name}, DELETE .../jobs/{name}?propagationPolicy=Background
  - apiGroups: ["batch"]
    resources: ["jobs"]
    verbs: ["create", "get", "delete"]
  # GET .../pods?labelSelector=job-name={name}
  - apiGroups: [""]
    resources: ["pods"]
    verbs: ["list"]
  # GET .../pods/{pod}/log
  - apiGroups: [""]
    resources: ["pods/log"]
    verbs: ["get"]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: RoleBinding
metadata:
  name: rr-hub-training
  namespace: roadrunner-fleet
  labels:
    app.kubernetes.io/name: rr-hub
    app.kubernetes.io/part-of: roadrunner-fleet
subjects:
  - kind: ServiceAccount
    name: rr-hub
    namespace: roadrunner-fleet
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: Role
  name: rr-hub-training
