// Entry points of the CPU rasterizer extension (see projection.cpp and rasterize.cpp).
#pragma once

#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)

#include <vector>

namespace gush3r {

std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats,
                                           torch::Tensor scales, torch::Tensor opacities,
                                           torch::Tensor sh, torch::Tensor viewmat,
                                           torch::Tensor K, int64_t width, int64_t height,
                                           int64_t sh_degree, double eps2d, double near_plane,
                                           double far_plane, double alpha_min);

std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats,
                                            torch::Tensor scales, torch::Tensor sh,
                                            torch::Tensor viewmat, torch::Tensor K,
                                            int64_t width, int64_t height, int64_t sh_degree,
                                            double eps2d, double near_plane, double far_plane,
                                            torch::Tensor radii, torch::Tensor v_means2d,
                                            torch::Tensor v_conics, torch::Tensor v_depths,
                                            torch::Tensor v_colors);

bool all_valid(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
               torch::Tensor opacities, torch::Tensor sh);

std::vector<torch::Tensor> bin_gaussians(torch::Tensor means2d, torch::Tensor depths,
                                         torch::Tensor radii, int64_t width, int64_t height);

std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics,
                                             torch::Tensor opacities, torch::Tensor feats,
                                             torch::Tensor radii, torch::Tensor tile_offsets,
                                             torch::Tensor tile_list,
                                             int64_t width, int64_t height, double alpha_min,
                                             double alpha_max, double T_min);

std::vector<torch::Tensor> rasterize_backward(
    torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities, torch::Tensor feats,
    torch::Tensor radii, torch::Tensor tile_offsets, torch::Tensor tile_list,
    torch::Tensor pair_src, torch::Tensor gauss_offsets, torch::Tensor T_final,
    torch::Tensor last, torch::Tensor g_feat, torch::Tensor g_alpha, int64_t width,
    int64_t height, double alpha_min, double alpha_max);

}  // namespace gush3r
