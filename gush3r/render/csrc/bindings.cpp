// Python bindings of the CPU rasterizer.
#include <torch/extension.h>

#include "ops.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "gush3r CPU 3D Gaussian rasterizer (forward and backward)";
  m.def("all_valid", &gush3r::all_valid);
  m.def("project_forward", &gush3r::project_forward);
  m.def("project_backward", &gush3r::project_backward);
  m.def("bin_gaussians", &gush3r::bin_gaussians);
  m.def("rasterize_forward", &gush3r::rasterize_forward);
  m.def("rasterize_backward", &gush3r::rasterize_backward);
}
