// Python bindings of the CPU rasterizer.
#include <torch/extension.h>

#include "ops.h"
#include "parallel.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "gush3r CPU 3D Gaussian rasterizer (forward and backward)";
  m.def("all_valid", &gush3r::all_valid);
  m.def("project_forward", &gush3r::project_forward);
  m.def("project_backward", &gush3r::project_backward);
  m.def("bin_gaussians", &gush3r::bin_gaussians);
  m.def("rasterize_forward", &gush3r::rasterize_forward);
  m.def("rasterize_backward", &gush3r::rasterize_backward);
  m.def("parallel_state", [] {
    const int64_t left = gush3r::serial_until().load() - gush3r::now_ns();
    return std::make_pair(gush3r::late_regions().load(), left > 0 ? left * 1e-9 : 0.0);
  }, "(regions whose helpers started late, seconds the loops still run on one thread)");
  m.def("run_serially_for", [](double seconds) {
    gush3r::serial_until().store(gush3r::now_ns() + static_cast<int64_t>(seconds * 1e9));
  }, "run the loops on the calling thread for the next `seconds` (0: from now on in parallel)");
}
