// Flush float32 denormals (|x| < 1.2e-38) to zero in every OpenMP thread.
//
// x86 CPUs take 10-100x longer on denormal operands and results. The SDF network's softplus
// with beta = 100 makes them from every pre-activation below about -0.87 (exp(-100 |x|)):
// on a trained SDF it was the largest cost of a CPU training step. The FTZ/DAZ flags belong
// to each thread, and torch.set_flush_denormal sets only the calling one, so a parallel
// region sets them in PyTorch's intra-op threads too (the extension links the same OpenMP
// runtime that PyTorch loaded); threads created later inherit them from their creator.

#include <ATen/Context.h>

bool flush_denormals(bool on) {
  bool ok = at::globalContext().setFlushDenormal(on);
#pragma omp parallel
  { at::globalContext().setFlushDenormal(on); }
  return ok;
}
