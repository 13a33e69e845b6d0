// hst::Forecaster: an HST compiled by `hst export --format aoti` (a .pt2 package), called from C++.
//
// Header only; needs libtorch (the one in the Python environment that built the package: a package runs
// only with the torch version and the kind of CPU that built it). See README.md beside this file.
//
//   hst::Forecaster model("hst.pt2");
//   std::vector<float> history(agents * model.num_hist() * 2, NAN);   // [A, H, 2], NaN = not seen
//   ... fill in each person's last num_hist() positions, one step per model.dt() seconds, the last = now
//   hst::Forecast f = model.run(history, agents);
//   f.mean(agent, step, f.most_likely())   // {x, y}, in the frame of the history
//
// What the model does inside (the frame it works in, the missing steps) is its own business: the inputs
// and outputs are in your frame, NaN where a step is missing. Outputs are kept as float32.
#pragma once

#include <ATen/ops/from_blob.h>
#include <ATen/ops/full.h>
#include <torch/csrc/inductor/aoti_package/model_package_loader.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <stdexcept>
#include <string>
#include <unordered_map>
#include <vector>

namespace hst {

// One forecast of A agents: F future steps, M modes shared by the scene.
struct Forecast {
  int agents = 0, future = 0, modes = 0;
  std::vector<float> means;       // [A, F, M, 2]
  std::vector<float> scale_tril;  // [A, F, M, 2, 2], lower-triangular Cholesky factor of each covariance
  std::vector<float> weights;     // [M], the scene's mode weights (softmax of the logits), summing to 1

  std::array<float, 2> mean(int agent, int step, int mode) const {
    const size_t i = ((static_cast<size_t>(agent) * future + step) * modes + mode) * 2;
    return {means[i], means[i + 1]};
  }
  // The covariance [[sxx, sxy], [sxy, syy]] as {sxx, sxy, syy}.
  std::array<float, 3> covariance(int agent, int step, int mode) const {
    const size_t i = ((static_cast<size_t>(agent) * future + step) * modes + mode) * 4;
    const float a = scale_tril[i], c = scale_tril[i + 2], d = scale_tril[i + 3];  // [[a, 0], [c, d]]
    return {a * a, a * c, c * c + d * d};
  }
  int most_likely() const {
    return static_cast<int>(std::max_element(weights.begin(), weights.end()) - weights.begin());
  }
};

class Forecaster {
 public:
  explicit Forecaster(const std::string& package_path) : loader_(package_path) {
    const auto meta = loader_.get_metadata();
    num_hist_ = meta_int(meta, "hstorch_num_hist", package_path);
    num_future_ = meta_int(meta, "hstorch_num_future", package_path);
    num_modes_ = meta_int(meta, "hstorch_num_modes", package_path);
    max_agents_ = meta.count("hstorch_max_agents") ? std::stoi(meta.at("hstorch_max_agents")) : 1024;
    dt_ = meta.count("hstorch_dt") ? std::stod(meta.at("hstorch_dt")) : NAN;
    const std::string names = meta.at("hstorch_inputs");  // e.g. "history" or "history,keypoints,head_yaw"
    size_t start = 0;
    while (start <= names.size()) {
      const size_t end = std::min(names.find(',', start), names.size());
      inputs_.push_back(names.substr(start, end - start));
      start = end + 1;
    }
  }

  int num_hist() const { return num_hist_; }      // H, the observed steps, the current one included
  int num_future() const { return num_future_; }  // F
  int num_modes() const { return num_modes_; }    // M
  int max_agents() const { return max_agents_; }
  double dt() const { return dt_; }               // seconds between steps; NaN if the export was not told
  bool reads(const std::string& input) const {    // "keypoints", "head_yaw"
    return std::find(inputs_.begin(), inputs_.end(), input) != inputs_.end();
  }

  // history: [A, H, 2] row-major, metres, NaN where a step is missing (a padding agent is all NaN).
  // keypoints: [A, H, 33, 3] (BlazePose order) and head_yaw: [A, H] (radians), for a model that reads
  // them; empty = not seen at any step.
  Forecast run(const std::vector<float>& history, int agents, const std::vector<float>& keypoints = {},
               const std::vector<float>& head_yaw = {}) {
    if (agents < 1 || agents > max_agents_)
      throw std::invalid_argument("agents must be in [1, " + std::to_string(max_agents_) + "], got " +
                                  std::to_string(agents));
    std::vector<at::Tensor> in;
    for (const auto& name : inputs_) {
      if (name == "history")
        in.push_back(tensor(history, {1, agents, num_hist_, 2}, "history"));
      else if (name == "keypoints")
        in.push_back(tensor(keypoints, {1, agents, num_hist_, 33, 3}, "keypoints"));
      else if (name == "head_yaw")
        in.push_back(tensor(head_yaw, {1, agents, num_hist_, 1}, "head_yaw"));
      else
        throw std::runtime_error("the package takes an input this header does not know: " + name);
    }
    const std::vector<at::Tensor> out = loader_.boxed_run(std::move(in));  // means, scale_tril, logits
    Forecast f;
    f.agents = agents;
    f.future = num_future_;
    f.modes = num_modes_;
    f.means = values(out.at(0));
    f.scale_tril = values(out.at(1));
    f.weights = values(out.at(2));  // logits [1, M] -> their softmax
    const float top = *std::max_element(f.weights.begin(), f.weights.end());
    float sum = 0;
    for (float& w : f.weights) sum += (w = std::exp(w - top));
    for (float& w : f.weights) w /= sum;
    return f;
  }

 private:
  static int meta_int(const std::unordered_map<std::string, std::string>& meta, const std::string& key,
                      const std::string& path) {
    const auto it = meta.find(key);
    if (it == meta.end())
      throw std::runtime_error(path + ": no " + key + " in the package's metadata (made by an older "
                               "hstorch? export it again with hst export --format aoti)");
    return std::stoi(it->second);
  }
  // A copy of `data` as a float32 tensor of `shape`; an empty vector: all NaN (not seen).
  static at::Tensor tensor(const std::vector<float>& data, std::vector<int64_t> shape, const std::string& name) {
    int64_t n = 1;
    for (int64_t s : shape) n *= s;
    if (data.empty()) return at::full(shape, NAN, at::kFloat);
    if (static_cast<int64_t>(data.size()) != n)
      throw std::invalid_argument(name + " holds " + std::to_string(data.size()) + " numbers; " +
                                  std::to_string(n) + " expected for its shape");
    return at::from_blob(const_cast<float*>(data.data()), shape, at::kFloat).clone();
  }
  static std::vector<float> values(const at::Tensor& t) {
    const at::Tensor c = t.to(at::kFloat).contiguous();
    return std::vector<float>(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
  }

  torch::inductor::AOTIModelPackageLoader loader_;
  std::vector<std::string> inputs_;
  int num_hist_ = 0, num_future_ = 0, num_modes_ = 0, max_agents_ = 1024;
  double dt_ = NAN;
};

}  // namespace hst
