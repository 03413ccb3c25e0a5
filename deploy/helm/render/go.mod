module abpolicy.invalid/deploy/helm/render

go 1.19
