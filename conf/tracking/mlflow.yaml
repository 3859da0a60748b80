# MLflow tracking; the default is a local sqlite store under outputs/.
# Open it with: mlflow ui --backend-store-uri sqlite:///outputs/mlflow.db
defaults:
  - /schema/tracking/mlflow@_here_
  - _self_
