"""gsplat's rasterization constants, shared by every rasterizer of this package (rules: rasterize's docstring)."""

ALPHA_MAX = 0.999        # alpha = min(0.999, opacity * exp(-0.5 d^T conic d))
ALPHA_MIN = 1.0 / 255.0  # a Gaussian below this alpha is skipped
T_MIN = 1e-4             # compositing stops before the transmittance reaches this
EPS_2D = 0.3             # low-pass added to every 2-D covariance (pixels^2)
NEAR = 0.01              # Gaussians with camera z at or below this are culled
