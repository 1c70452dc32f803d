"""3D Gaussian splatting: rasterizer backends behind one function, with gsplat's conventions."""
