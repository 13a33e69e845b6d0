// forecast: one forecast from an HST package (hst export --format aoti) for the people in a CSV file.
//
//   forecast hst.pt2 history.csv > forecast.csv
//   forecast hst.pt2 history.csv --time 200 > forecast.csv    # also: the median time of one call
//
// In: a header naming the columns, then one row per person and step:
//   agent   any name (the output uses it)
//   step    0 = now, -1 = one model step (dt) before, ..., down to -(H-1); older rows are left out
//   x, y    metres, in any fixed frame; empty or nan where the person was not seen
//   head_yaw, k0 .. k98   optional: head yaw (radians) and the 33 x 3 keypoints (BlazePose order,
//                         keypoint j's x, y, z in k{3j}, k{3j+1}, k{3j+2}), for a model that reads them
// Out (stdout): agent,mode,weight,step,x,y,sxx,sxy,syy for every agent, mode and future step 1 .. F:
// the mode's mean and covariance, in the input's frame. Errors name the file, line and column.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include "hst_forecaster.hpp"

namespace {

std::string trim(const std::string& s) {
  const size_t a = s.find_first_not_of(" \t\r"), b = s.find_last_not_of(" \t\r");
  return a == std::string::npos ? std::string() : s.substr(a, b - a + 1);
}

// The fields of a line, each without the spaces around it (and a Windows line end's \r).
std::vector<std::string> split(std::string line) {
  if (!line.empty() && line.back() == '\r') line.pop_back();
  std::vector<std::string> out;
  std::stringstream ss(line);
  std::string field;
  while (std::getline(ss, field, ',')) out.push_back(trim(field));
  if (!line.empty() && line.back() == ',') out.emplace_back();  // getline drops a last, empty field
  return out;
}

[[noreturn]] void fail(const std::string& where, const std::string& what) {
  std::cerr << "forecast: " << where << ": " << what << "\n";
  std::exit(2);
}

float number(const std::string& text, const std::string& where) {
  if (text.empty() || text == "nan" || text == "NaN") return NAN;
  size_t used = 0;
  float v = 0;
  try {
    v = std::stof(text, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used != text.size() || !std::isfinite(v)) fail(where, "'" + text + "' is not a number");
  return v;
}

}  // namespace

int main(int argc, char** argv) {
  int repeats = 0;
  if (argc == 5 && std::string(argv[3]) == "--time") repeats = std::atoi(argv[4]);
  if (!(argc == 3 || (argc == 5 && repeats > 0))) {
    std::cerr << "usage: forecast MODEL.pt2 HISTORY.csv [--time CALLS] > FORECAST.csv\n";
    return 2;
  }
  const std::string csv = argv[2];
  std::ifstream file(csv);
  if (!file) fail(csv, "cannot open it");
  std::unique_ptr<hst::Forecaster> model;
  try {
    model = std::make_unique<hst::Forecaster>(argv[1]);
  } catch (const std::exception& e) {
    fail(argv[1], std::string("not a loadable hstorch AOTInductor package (") + e.what() + ")");
  }
  const int H = model->num_hist();

  std::string line;
  if (!std::getline(file, line)) fail(csv, "empty file (a header is expected: agent,step,x,y)");
  if (line.rfind("\xEF\xBB\xBF", 0) == 0) line.erase(0, 3);  // a UTF-8 byte order mark
  const std::vector<std::string> header = split(line);
  std::map<std::string, int> column;
  for (size_t i = 0; i < header.size(); ++i) column[header[i]] = static_cast<int>(i);
  for (const char* need : {"agent", "step", "x", "y"})
    if (!column.count(need)) fail(csv + ":1", std::string("no column '") + need + "' in the header");
  const bool has_yaw = column.count("head_yaw") > 0;
  bool has_kp = column.count("k0") > 0;
  for (int k = 0; has_kp && k < 99; ++k)
    if (!column.count("k" + std::to_string(k))) fail(csv + ":1", "k0 is there but k" + std::to_string(k) + " is not");

  std::vector<std::string> agents;      // in order of first appearance
  std::map<std::string, int> index;
  std::map<std::pair<int, int>, std::vector<float>> rows;  // (agent, slot) -> x, y, head_yaw, k0 .. k98
  int lineno = 1, older = 0;
  while (std::getline(file, line)) {
    ++lineno;
    if (trim(line).empty()) continue;
    const std::vector<std::string> f = split(line);
    const std::string where = csv + ":" + std::to_string(lineno);
    if (f.size() != header.size())
      fail(where, std::to_string(f.size()) + " fields, the header has " + std::to_string(header.size()));
    const std::string& name = f[column["agent"]];
    if (name.empty()) fail(where + ": agent", "empty");
    const float step = number(f[column["step"]], where + ": step");
    if (std::isnan(step) || step != std::floor(step) || step > 0)
      fail(where + ": step", "'" + f[column["step"]] + "' is not a whole number <= 0 (0 = now)");
    if (step < -(H - 1)) {
      ++older;
      continue;
    }
    if (!index.count(name)) {
      index[name] = static_cast<int>(agents.size());
      agents.push_back(name);
    }
    const auto key = std::make_pair(index[name], static_cast<int>(step) + H - 1);
    if (rows.count(key)) fail(where, "a second row for agent " + name + " at step " + f[column["step"]]);
    std::vector<float> v = {number(f[column["x"]], where + ": x"), number(f[column["y"]], where + ": y")};
    if (std::isnan(v[0]) != std::isnan(v[1])) fail(where, "x and y must both be given or both missing");
    v.push_back(has_yaw ? number(f[column["head_yaw"]], where + ": head_yaw") : NAN);
    for (int k = 0; k < 99; ++k)
      v.push_back(has_kp ? number(f[column["k" + std::to_string(k)]], where + ": k" + std::to_string(k)) : NAN);
    rows[key] = v;
  }
  if (agents.empty()) fail(csv, "no rows within the model's " + std::to_string(H) + " history steps");
  if (older) std::cerr << "forecast: left out " << older << " rows older than step " << -(H - 1) << "\n";

  const int A = static_cast<int>(agents.size());
  std::vector<float> history(static_cast<size_t>(A) * H * 2, NAN), yaw, keypoints;
  if (model->reads("head_yaw") && has_yaw) yaw.assign(static_cast<size_t>(A) * H, NAN);
  if (model->reads("keypoints") && has_kp) keypoints.assign(static_cast<size_t>(A) * H * 99, NAN);
  for (const auto& [key, v] : rows) {
    const size_t at = static_cast<size_t>(key.first) * H + key.second;
    history[at * 2] = v[0];
    history[at * 2 + 1] = v[1];
    if (!yaw.empty()) yaw[at] = v[2];
    for (int k = 0; k < 99 && !keypoints.empty(); ++k) keypoints[at * 99 + k] = v[3 + k];
  }

  hst::Forecast out;
  try {
    out = model->run(history, A, keypoints, yaw);
  } catch (const std::exception& e) {
    fail(argv[1], e.what());
  }
  if (repeats) {  // the calls a robot makes: inputs copied in, outputs copied out, every time
    std::vector<double> ms;
    for (int i = 0; i < repeats + 5; ++i) {
      const auto start = std::chrono::steady_clock::now();
      out = model->run(history, A, keypoints, yaw);
      const std::chrono::duration<double, std::milli> took = std::chrono::steady_clock::now() - start;
      if (i >= 5) ms.push_back(took.count());  // after 5 warm-up calls
    }
    std::sort(ms.begin(), ms.end());
    std::fprintf(stderr, "forecast: %d agents, median %.4f ms, p95 %.4f ms over %d calls\n", A, ms[ms.size() / 2],
                 ms[std::min(ms.size() - 1, ms.size() * 95 / 100)], repeats);
  }
  std::printf("agent,mode,weight,step,x,y,sxx,sxy,syy\n");
  for (int a = 0; a < A; ++a)
    for (int m = 0; m < out.modes; ++m)
      for (int t = 0; t < out.future; ++t) {
        const auto mu = out.mean(a, t, m);
        const auto s = out.covariance(a, t, m);
        std::printf("%s,%d,%.9g,%d,%.9g,%.9g,%.9g,%.9g,%.9g\n", agents[a].c_str(), m, out.weights[m], t + 1, mu[0],
                    mu[1], s[0], s[1], s[2]);
      }
  return 0;
}
