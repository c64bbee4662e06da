// Dense stereo core: see include/softtrack/disparity_to_cloud.h.
#include "softtrack/disparity_to_cloud.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <exception>
#include <sstream>
#include <thread>
#include <vector>

#include <opencv2/core/utility.hpp>
#include <opencv2/imgproc.hpp>

namespace softtrack
{

std::string checkStereoGeometry(const StereoGeometry& g)
{
  std::ostringstream why;
  if (!(std::isfinite(g.fx) && g.fx > 0.0) || !(std::isfinite(g.fy) && g.fy > 0.0))
    why << "focal length is zero or invalid (fx " << g.fx << ", fy " << g.fy << ")";
  else if (!(std::isfinite(g.baseline) && g.baseline > 0.0))
    why << "baseline is zero or invalid (" << g.baseline
        << "; expected right P[3] = -fx * baseline < 0)";
  else if (!std::isfinite(g.cx) || !std::isfinite(g.cy) || !std::isfinite(g.delta_cx))
    why << "principal point is not finite";
  return why.str();
}

StereoGeometry geometryFromProjections(const cv::Matx34d& left, const cv::Matx34d& right)
{
  StereoGeometry g;
  g.fx = left(0, 0);
  g.fy = left(1, 1);
  g.cx = left(0, 2);
  g.cy = left(1, 2);
  // Right P(0,3) = -fx' * B (fx' of the right camera, equal to fx after rectification).
  g.baseline = right(0, 0) != 0.0 ? -right(0, 3) / right(0, 0) : 0.0;
  g.delta_cx = left(0, 2) - right(0, 2);
  return g;
}

cv::Matx34d downsampleProjection(const cv::Matx34d& projection, int factor)
{
  cv::Matx34d p = projection;
  const double s = 1.0 / factor;
  for (int col = 0; col < 4; ++col)
  {
    p(0, col) *= s;
    p(1, col) *= s;
  }
  // Pixel centres: full-resolution pixel centre c maps to (c + 0.5) / factor - 0.5. The shift
  // is (0.5 s - 0.5) * P(2, col) added to rows 0 and 1 (P(2,2) = 1 for a pinhole camera).
  const double shift = 0.5 * s - 0.5;
  for (int col = 0; col < 4; ++col)
  {
    p(0, col) += shift * projection(2, col);
    p(1, col) += shift * projection(2, col);
  }
  return p;
}

cv::Size downsampledSize(const cv::Size& full_size, int factor)
{
  return cv::Size(full_size.width / factor, full_size.height / factor);
}

RectifyMaps buildRectifyMaps(const cv::Matx33d& camera_matrix, const cv::Mat& distortion,
                             const cv::Matx33d& rectification, const cv::Matx34d& projection,
                             const cv::Size& full_size, int factor)
{
  RectifyMaps maps;
  const cv::Matx34d p = downsampleProjection(projection, factor);
  const cv::Matx33d new_camera(p(0, 0), p(0, 1), p(0, 2), p(1, 0), p(1, 1), p(1, 2), p(2, 0),
                               p(2, 1), p(2, 2));
  cv::initUndistortRectifyMap(camera_matrix, distortion, rectification, new_camera,
                              downsampledSize(full_size, factor), CV_16SC2, maps.map1, maps.map2);
  return maps;
}

void rectifyImage(const cv::Mat& raw, const RectifyMaps& maps, cv::Mat& rectified)
{
  CV_Assert(rectified.size() == maps.map1.size() && rectified.type() == raw.type());
  cv::remap(raw, rectified, maps.map1, maps.map2, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
}

void downsampleImage(const cv::Mat& image, int factor, cv::Mat& downsampled)
{
  const cv::Size size = downsampledSize(image.size(), factor);
  CV_Assert(downsampled.size() == size && downsampled.type() == image.type());
  if (factor == 1)
    image.copyTo(downsampled);
  else
    cv::resize(image(cv::Rect(0, 0, size.width * factor, size.height * factor)), downsampled, size,
               0.0, 0.0, cv::INTER_AREA);
}

MatcherSettings normalizeMatcherSettings(const MatcherSettings& in)
{
  MatcherSettings s = in;
  s.num_disparities = std::max(16, ((s.num_disparities + 15) / 16) * 16);
  const int min_block = s.algorithm == MatcherSettings::BM ? 5 : 1;
  s.block_size = std::max(min_block, s.block_size | 1);
  if (s.algorithm == MatcherSettings::BM)
    s.block_size = std::min(s.block_size, 255);
  s.prefilter_size = std::min(255, std::max(5, s.prefilter_size | 1));
  s.prefilter_cap = std::min(63, std::max(1, s.prefilter_cap));
  s.uniqueness_ratio = std::max(0, s.uniqueness_ratio);
  s.texture_threshold = std::max(0, s.texture_threshold);
  s.speckle_window_size = std::max(0, s.speckle_window_size);
  s.speckle_range = std::max(0, s.speckle_range);
  const int area = s.block_size * s.block_size;
  if (s.p1 <= 0)
    s.p1 = 8 * area;
  if (s.p2 <= 0)
    s.p2 = 32 * area;
  if (s.p2 <= s.p1)  // OpenCV requires P2 > P1
    s.p2 = s.p1 + 1;
  s.threads = std::min(16, std::max(1, s.threads));
  return s;
}

namespace
{
cv::Ptr<cv::StereoMatcher> makeMatcher(const MatcherSettings& s)
{
  if (s.algorithm == MatcherSettings::BM)
  {
    cv::Ptr<cv::StereoBM> bm = cv::StereoBM::create(s.num_disparities, s.block_size);
    bm->setMinDisparity(s.min_disparity);
    bm->setPreFilterType(cv::StereoBM::PREFILTER_XSOBEL);
    bm->setPreFilterSize(s.prefilter_size);
    bm->setPreFilterCap(s.prefilter_cap);
    bm->setTextureThreshold(s.texture_threshold);
    bm->setUniquenessRatio(s.uniqueness_ratio);
    bm->setSpeckleWindowSize(s.speckle_window_size);
    bm->setSpeckleRange(s.speckle_range * 16);  // BM compares fixed-point values
    bm->setDisp12MaxDiff(s.disp12_max_diff);
    return bm;
  }
  // SGBM multiplies speckleRange by 16 itself.
  return cv::StereoSGBM::create(s.min_disparity, s.num_disparities, s.block_size, s.p1, s.p2,
                                s.disp12_max_diff, s.prefilter_cap, s.uniqueness_ratio,
                                s.speckle_window_size, s.speckle_range, s.sgbm_mode);
}
}  // namespace

DisparityMatcher::DisparityMatcher(const MatcherSettings& settings)
  : settings_(normalizeMatcherSettings(settings))
{
  for (int i = 0; i < settings_.threads; ++i)
    matchers_.push_back(makeMatcher(settings_));
}

void DisparityMatcher::compute(const cv::Mat& left_gray, const cv::Mat& right_gray,
                               cv::Mat& disparity16)
{
  CV_Assert(left_gray.type() == CV_8UC1 && right_gray.type() == CV_8UC1 &&
            left_gray.size() == right_gray.size());
  const int rows = left_gray.rows, overlap = stripeOverlap();
  // stripes much thinner than their overlap would mostly match the overlap
  const int stripes = std::min<int>(static_cast<int>(matchers_.size()), std::max(1, rows / (4 * overlap)));
  if (stripes <= 1)
  {
    matchers_[0]->compute(left_gray, right_gray, disparity16);
    return;
  }
  disparity16.create(left_gray.size(), CV_16SC1);
  std::vector<std::exception_ptr> errors(stripes);
  auto match_stripe = [&](int i) {
    try
    {
      const int y0 = rows * i / stripes, y1 = rows * (i + 1) / stripes;
      const int a = std::max(0, y0 - overlap), b = std::min(rows, y1 + overlap);
      cv::Mat part;
      matchers_[i]->compute(left_gray.rowRange(a, b), right_gray.rowRange(a, b), part);
      part.rowRange(y0 - a, y1 - a).copyTo(disparity16.rowRange(y0, y1));
    }
    catch (...)
    {
      errors[i] = std::current_exception();
    }
  };
  std::vector<std::thread> helpers;
  for (int i = 1; i < stripes; ++i)
    helpers.emplace_back(match_stripe, i);
  match_stripe(0);  // the calling thread takes a stripe too
  for (auto& t : helpers)
    t.join();
  for (const auto& e : errors)
    if (e)
      std::rethrow_exception(e);
}

namespace
{
/// Colour bytes (b, g, r) of pixel `u` of an image row.
inline void pixelBgr(const uint8_t* row, int u, ColorOrder order, uint8_t bgr[3])
{
  switch (order)
  {
    case ColorOrder::BGR:
      bgr[0] = row[3 * u];
      bgr[1] = row[3 * u + 1];
      bgr[2] = row[3 * u + 2];
      break;
    case ColorOrder::RGB:
      bgr[0] = row[3 * u + 2];
      bgr[1] = row[3 * u + 1];
      bgr[2] = row[3 * u];
      break;
    case ColorOrder::MONO:
      bgr[0] = bgr[1] = bgr[2] = row[u];
      break;
  }
}
}  // namespace

std::size_t disparityToCloud(const cv::Mat& disparity16, int16_t invalid_threshold,
                             const cv::Mat& left_color, ColorOrder color_order,
                             const StereoGeometry& g, const PointLayout& out)
{
  CV_Assert(disparity16.type() == CV_16SC1 && left_color.size() == disparity16.size());
  CV_Assert(left_color.type() == (color_order == ColorOrder::MONO ? CV_8UC1 : CV_8UC3));
  CV_Assert(out.data != nullptr && out.point_step >= 12);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // Z = fx B / (d - delta_cx) with d = raw / 16: precompute fx B * 16 and delta_cx * 16.
  const double fb16 = g.fx * g.baseline * 16.0;
  const double delta16 = g.delta_cx * 16.0;
  const double inv_fx = 1.0 / g.fx, inv_fy = 1.0 / g.fy;
  std::atomic<std::size_t> valid_total{ 0 };
  // Rows are independent: split them over OpenCV's threads (the cloud is ~7 MB at 640x360).
  cv::parallel_for_(cv::Range(0, disparity16.rows), [&](const cv::Range& rows) {
    std::size_t valid = 0;
    for (int v = rows.start; v < rows.end; ++v)
    {
      const int16_t* disparity_row = disparity16.ptr<int16_t>(v);
      const uint8_t* color_row = left_color.ptr<uint8_t>(v);
      uint8_t* point = out.data + v * out.row_step;
      const double y_factor = (v - g.cy) * inv_fy;
      for (int u = 0; u < disparity16.cols; ++u, point += out.point_step)
      {
        float xyz[3] = { nan, nan, nan };
        const int16_t raw = disparity_row[u];
        const double shifted = raw - delta16;
        if (raw >= invalid_threshold && shifted > 0.0)
        {
          const double z = fb16 / shifted;
          xyz[0] = static_cast<float>((u - g.cx) * inv_fx * z);
          xyz[1] = static_cast<float>(y_factor * z);
          xyz[2] = static_cast<float>(z);
          ++valid;
        }
        std::memcpy(point + out.xyz_offset, xyz, sizeof(xyz));
        uint8_t bgra[4] = { 0, 0, 0, 255 };
        pixelBgr(color_row, u, color_order, bgra);
        std::memcpy(point + out.rgb_offset, bgra, sizeof(bgra));
      }
    }
    valid_total += valid;
  });
  return valid_total;
}

cv::Mat disparityToDepth(const cv::Mat& disparity16, int16_t invalid_threshold,
                         const StereoGeometry& g)
{
  CV_Assert(disparity16.type() == CV_16SC1);
  cv::Mat depth(disparity16.size(), CV_32FC1);
  const double fb16 = g.fx * g.baseline * 16.0;
  const double delta16 = g.delta_cx * 16.0;
  for (int v = 0; v < disparity16.rows; ++v)
  {
    const int16_t* d = disparity16.ptr<int16_t>(v);
    float* z = depth.ptr<float>(v);
    for (int u = 0; u < disparity16.cols; ++u)
    {
      const double shifted = d[u] - delta16;
      z[u] = (d[u] >= invalid_threshold && shifted > 0.0)
                 ? static_cast<float>(fb16 / shifted)
                 : std::numeric_limits<float>::quiet_NaN();
    }
  }
  return depth;
}

std::string stripLeadingSlashes(const std::string& frame_id)
{
  const std::size_t first = frame_id.find_first_not_of('/');
  return first == std::string::npos ? std::string() : frame_id.substr(first);
}

DisparityErrors compareDisparity(const cv::Mat& disparity16, int16_t invalid_threshold, int factor,
                                 const cv::Mat& reference, double bad_threshold)
{
  CV_Assert(disparity16.type() == CV_16SC1 && factor >= 1);
  cv::Mat reference_px;
  reference.convertTo(reference_px, CV_32F);
  DisparityErrors errors;
  double error_sum = 0.0;
  std::size_t bad = 0;
  std::vector<float> abs_errors;
  for (int v = 0; v < reference_px.rows; ++v)
  {
    const float* ref = reference_px.ptr<float>(v);
    const int v_est = std::min(disparity16.rows - 1, v / factor);
    const int16_t* est = disparity16.ptr<int16_t>(v_est);
    for (int u = 0; u < reference_px.cols; ++u)
    {
      if (!(ref[u] > 0.0f))
        continue;
      ++errors.reference_pixels;
      const int16_t raw = est[std::min(disparity16.cols - 1, u / factor)];
      if (raw < invalid_threshold)
        continue;
      const double error = std::fabs(raw / 16.0 * factor - ref[u]);
      ++errors.compared_pixels;
      error_sum += error;
      abs_errors.push_back(static_cast<float>(error));
      bad += error > bad_threshold;
    }
  }
  if (errors.compared_pixels > 0)
  {
    errors.end_point_error = error_sum / errors.compared_pixels;
    errors.bad_rate = static_cast<double>(bad) / errors.compared_pixels;
    std::nth_element(abs_errors.begin(), abs_errors.begin() + abs_errors.size() / 2, abs_errors.end());
    errors.median_error = abs_errors[abs_errors.size() / 2];
  }
  if (errors.reference_pixels > 0)
    errors.coverage = static_cast<double>(errors.compared_pixels) / errors.reference_pixels;
  return errors;
}

}  // namespace softtrack
