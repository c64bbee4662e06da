// softtrack_stereo_eval: one rectified stereo pair through the dense-cloud core, as the DenseCloud
// nodelet does: --path raw (default, the nodelet's default: remap tables built from an ideal
// rectified camera straight to the working resolution) or --path rectified (~rectified true: area
// downsampling); then grey, match, depth. Prints one JSON line
// with the valid fraction and, given a reference disparity, end-point error and bad-pixel rate;
// optionally writes the depth map (32-bit float TIFF, NaN = unknown) for tools/eval_dense_cloud.py.
//
// softtrack_stereo_eval LEFT.png RIGHT.png --fx F --cx CX --cy CY --baseline B [--delta-cx D]
//     [--factor 2] [--path raw|rectified]
//     [--reference-disparity REF.png] [--depth-out DEPTH.tiff] [--algorithm bm|sgbm]
//     [--num-disparities N] [--block-size N] [--uniqueness N] [--speckle-size N] [--speckle-range N]
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <map>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "softtrack/disparity_to_cloud.h"

namespace
{
int usage(const std::string& message)
{
  std::cerr << "softtrack_stereo_eval: error: " << message << "\n"
            << "usage: softtrack_stereo_eval LEFT RIGHT --fx F --cx CX --cy CY --baseline B [--delta-cx D]\n"
               "       [--factor N] [--path raw|rectified]\n"
               "       [--reference-disparity PNG] [--depth-out TIFF] [--algorithm bm|sgbm]\n"
               "       [--num-disparities N] [--block-size N] [--uniqueness N] [--speckle-size N]\n"
               "       [--speckle-range N]\n";
  return 2;
}

bool parseNumber(const std::string& text, double& value)
{
  char* end = nullptr;
  value = std::strtod(text.c_str(), &end);
  return end != text.c_str() && *end == '\0';
}
}  // namespace

int main(int argc, char** argv)
{
  std::vector<std::string> positional;
  std::map<std::string, std::string> options;
  for (int i = 1; i < argc; ++i)
  {
    const std::string arg = argv[i];
    if (arg.rfind("--", 0) == 0)
    {
      if (i + 1 >= argc)
        return usage("option " + arg + " needs a value");
      options[arg.substr(2)] = argv[++i];
    }
    else
      positional.push_back(arg);
  }
  if (positional.size() != 2)
    return usage("expected LEFT and RIGHT image paths");

  std::map<std::string, double> numbers = { { "fx", 0.0 }, { "cx", 0.0 }, { "cy", 0.0 }, { "baseline", 0.0 },
                                            { "delta-cx", 0.0 }, { "factor", 2.0 } };
  softtrack::MatcherSettings settings;
  std::map<std::string, int*> matcher_options = { { "num-disparities", &settings.num_disparities },
                                                  { "block-size", &settings.block_size },
                                                  { "uniqueness", &settings.uniqueness_ratio },
                                                  { "speckle-size", &settings.speckle_window_size },
                                                  { "speckle-range", &settings.speckle_range } };
  for (const auto& option : options)
  {
    double value = 0.0;
    if (option.first == "reference-disparity" || option.first == "depth-out" || option.first == "path")
      continue;
    if (option.first == "algorithm")
    {
      if (option.second != "bm" && option.second != "sgbm")
        return usage("--algorithm must be bm or sgbm");
      settings.algorithm =
          option.second == "bm" ? softtrack::MatcherSettings::BM : softtrack::MatcherSettings::SGBM;
      continue;
    }
    if (!parseNumber(option.second, value))
      return usage("--" + option.first + " needs a number, got '" + option.second + "'");
    if (numbers.count(option.first))
      numbers[option.first] = value;
    else if (matcher_options.count(option.first))
      *matcher_options[option.first] = static_cast<int>(value);
    else
      return usage("unknown option --" + option.first);
  }
  const int factor = static_cast<int>(numbers["factor"]);
  if (factor < 1)
    return usage("--factor must be >= 1");

  const cv::Mat left = cv::imread(positional[0], cv::IMREAD_COLOR);
  const cv::Mat right = cv::imread(positional[1], cv::IMREAD_COLOR);
  if (left.empty() || right.empty())
    return usage("cannot read " + (left.empty() ? positional[0] : positional[1]));
  if (left.size() != right.size())
    return usage("left and right images have different sizes");

  const cv::Size size = softtrack::downsampledSize(left.size(), factor);
  cv::Mat left_small(size, left.type()), right_small(size, right.type());
  const std::string path = options.count("path") ? options["path"] : "raw";
  if (path == "rectified")
  {
    // The nodelet with ~rectified true: area downsampling.
    softtrack::downsampleImage(left, factor, left_small);
    softtrack::downsampleImage(right, factor, right_small);
  }
  else if (path == "raw")
  {
    // The nodelet's default: remap tables from camera_info (here an ideal rectified camera:
    // D = 0, R = I, K = P) straight to the working resolution.
    const cv::Matx33d k(numbers["fx"], 0, numbers["cx"], 0, numbers["fx"], numbers["cy"], 0, 0, 1);
    const cv::Matx34d p(numbers["fx"], 0, numbers["cx"], 0, 0, numbers["fx"], numbers["cy"], 0, 0, 0, 1, 0);
    if (!(numbers["fx"] > 0))
      return usage("--path raw needs --fx (and --cx, --cy)");
    const softtrack::RectifyMaps maps = softtrack::buildRectifyMaps(
        k, cv::Mat::zeros(1, 5, CV_64F), cv::Matx33d::eye(), p, left.size(), factor);
    softtrack::rectifyImage(left, maps, left_small);
    softtrack::rectifyImage(right, maps, right_small);
  }
  else
    return usage("--path must be raw or rectified");
  cv::Mat left_gray, right_gray, disparity16;
  cv::cvtColor(left_small, left_gray, cv::COLOR_BGR2GRAY);
  cv::cvtColor(right_small, right_gray, cv::COLOR_BGR2GRAY);
  softtrack::DisparityMatcher matcher(settings);
  matcher.compute(left_gray, right_gray, disparity16);
  const int16_t invalid_below = matcher.invalidThreshold();

  std::printf("{\"width\": %d, \"height\": %d, \"factor\": %d, \"min_disparity\": %d, "
              "\"num_disparities\": %d, \"valid_fraction\": %.4f",
              size.width, size.height, factor, matcher.settings().min_disparity,
              matcher.settings().num_disparities,
              cv::countNonZero(disparity16 >= invalid_below) / static_cast<double>(size.area()));
  if (options.count("reference-disparity"))
  {
    const cv::Mat reference = cv::imread(options["reference-disparity"], cv::IMREAD_UNCHANGED);
    if (reference.empty() || reference.channels() != 1)
      return usage("cannot read a single-channel disparity from " + options["reference-disparity"]);
    const softtrack::DisparityErrors errors =
        softtrack::compareDisparity(disparity16, invalid_below, factor, reference, 3.0);
    std::printf(", \"end_point_error_px\": %.3f, \"median_error_px\": %.3f, \"bad3_rate\": %.4f, "
                "\"coverage\": %.4f, \"reference_pixels\": %zu",
                errors.end_point_error, errors.median_error, errors.bad_rate, errors.coverage,
                errors.reference_pixels);
  }
  if (options.count("depth-out"))
  {
    softtrack::StereoGeometry geometry;
    geometry.fx = numbers["fx"] / factor;
    geometry.fy = geometry.fx;
    geometry.baseline = numbers["baseline"];
    geometry.delta_cx = numbers["delta-cx"] / factor;
    const std::string problem = softtrack::checkStereoGeometry(geometry);
    if (!problem.empty())
      return usage("--fx/--baseline: " + problem);
    const cv::Mat depth = softtrack::disparityToDepth(disparity16, invalid_below, geometry);
    if (!cv::imwrite(options["depth-out"], depth))
      return usage("cannot write " + options["depth-out"]);
  }
  std::printf("}\n");
  return 0;
}
