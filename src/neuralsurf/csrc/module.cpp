// The neuralsurf CPU extension: the fused hash-grid kernels and the denormal switch.

#include <torch/extension.h>

torch::Tensor hash_forward(torch::Tensor x, torch::Tensor table, torch::Tensor resolutions,
                           torch::Tensor dense, torch::Tensor offsets, torch::Tensor mask);
torch::Tensor hash_backward(torch::Tensor grad_out, torch::Tensor x, torch::Tensor table_shape_ref,
                            torch::Tensor resolutions, torch::Tensor dense, torch::Tensor offsets,
                            torch::Tensor mask);
bool flush_denormals(bool on);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &hash_forward, "hash encoding forward (CPU)");
  m.def("backward", &hash_backward, "hash encoding backward to the table (CPU)");
  m.def("flush_denormals", &flush_denormals,
        "set or clear flush-to-zero and denormals-are-zero in every OpenMP thread");
}
