"""Built-in predictors; importing this package registers them (see stopnet.prediction)."""
