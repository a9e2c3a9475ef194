# Optional: API keys from the Secret `lasernet-api-keys` (key `api-keys`: one key per line), mounted as a
# file and named by LASERNET_API_KEYS_FILE. A component rather than part of the base because the service
# refuses to start when LASERNET_API_KEYS_FILE names a file that is not there (an optional Secret that
# does not exist would mount an empty folder).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      group: apps
      version: v1
      kind: Deployment
      name: lasernet
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value:
          name: api-keys
          secret:
            secretName: lasernet-api-keys
            defaultMode: 288  # 0440: the owner and the pod's fsGroup (10001) may read
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value:
          name: api-keys
          mountPath: /etc/lasernet/api-keys
          readOnly: true
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: LASERNET_API_KEYS_FILE
          value: /etc/lasernet/api-keys/api-keys
