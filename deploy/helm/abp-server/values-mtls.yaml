# Example override: mutual TLS with bearer tokens, a fixed replica count (HPA off) and a stricter PDB.
#   helm install abp deploy/helm/abp-server -f deploy/helm/abp-server/values-mtls.yaml
# The Secrets are created beforehand, e.g. by cert-manager (server certificate with both serverAuth and
# clientAuth usages, since the exec health probe presents it) and from a token file:
#   kubectl create secret generic abp-tokens --from-file=tokens=./tokens.txt
replicaCount: 3

tls:
  enabled: true
  secretName: abp-server-tls
  serverName: abp-server.robots.svc
  clientCA:
    enabled: true
    secretName: abp-robots-ca

auth:
  enabled: true
  existingSecret: abp-tokens

autoscaling:
  enabled: false

podDisruptionBudget:
  minAvailable: 2

service:
  type: LoadBalancer
  annotations:
    service.beta.kubernetes.io/aws-load-balancer-type: nlb
