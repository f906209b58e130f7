apiVersion: v1
kind: ServiceAccount
metadata:
  name: adawam
automountServiceAccountToken: false
