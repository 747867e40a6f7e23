"""Image operations shared by the models and the metrics: the display transform and the SSIM map."""
