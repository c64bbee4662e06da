// Checks of the dense cloud's input messages: see include/softtrack/input_checks.h.
#include "softtrack/input_checks.h"

#include <algorithm>
#include <cmath>
#include <sstream>

#include <sensor_msgs/image_encodings.h>

namespace softtrack
{

namespace
{
/// Name and index of the first non-finite value of `values`, or "".
template <class Values>
std::string firstNonFinite(const Values& values, const char* name)
{
  for (std::size_t i = 0; i < values.size(); ++i)
    if (!std::isfinite(values[i]))
    {
      std::ostringstream where;
      where << name << "[" << i << "] = " << values[i];
      return where.str();
    }
  return "";
}
}  // namespace

std::string checkImageLayout(const sensor_msgs::Image& image)
{
  std::size_t channels = 0;
  try
  {
    channels = sensor_msgs::image_encodings::numChannels(image.encoding);
  }
  catch (const std::exception&)
  {
    return "unknown encoding '" + image.encoding + "'";
  }
  const std::size_t bytes_per_pixel =
      channels * std::max(1, sensor_msgs::image_encodings::bitDepth(image.encoding) / 8);
  // size_t arithmetic: width, step and height are uint32 and their products overflow 32 bits.
  const std::size_t row_bytes = static_cast<std::size_t>(image.width) * bytes_per_pixel;
  const std::size_t needed = static_cast<std::size_t>(image.step) * image.height;
  if (image.step < row_bytes || image.data.size() < needed)
  {
    std::ostringstream why;
    why << image.width << "x" << image.height << " " << image.encoding << " image with step " << image.step
        << " (a row needs " << row_bytes << ") and " << image.data.size() << " bytes of data (needs "
        << needed << ")";
    return why.str();
  }
  return "";
}

std::string checkCameraInfo(const sensor_msgs::CameraInfo& info, bool rectified, const std::string& side)
{
  const std::string prefix = side + " camera_info: ";
  for (const std::string& bad : { firstNonFinite(info.K, "K"), firstNonFinite(info.D, "D"),
                                  firstNonFinite(info.R, "R"), firstNonFinite(info.P, "P") })
    if (!bad.empty())
      return prefix + "non-finite value " + bad;
  if (info.P[8] != 0.0 || info.P[9] != 0.0 || info.P[10] != 1.0 || info.P[11] != 0.0)
    return prefix + "projection P's last row is not [0 0 1 0] (an uncalibrated camera has P = 0)";
  // P = [fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0] is the camera of the rectified image, whether we rectify
  // (raw input) or not: fx = fy = 0 rectified every pixel from one point (an all-black image, published
  // without a word), a negative fx mirrored the image. A size of 0 is left to the size check.
  if (!(info.P[0] > 0.0) || !(info.P[5] > 0.0))
  {
    std::ostringstream why;
    why << prefix << "projection P has a zero or negative focal length (fx " << info.P[0] << ", fy " << info.P[5]
        << ")";
    return why.str();
  }
  if ((info.width > 0 && !(info.P[2] >= 0.0 && info.P[2] < info.width)) ||
      (info.height > 0 && !(info.P[6] >= 0.0 && info.P[6] < info.height)))
  {
    std::ostringstream why;
    why << prefix << "projection P's principal point (" << info.P[2] << ", " << info.P[6] << ") is outside the "
        << info.width << "x" << info.height << " image";
    return why.str();
  }
  if (info.binning_x > 1 || info.binning_y > 1)
    return prefix + "binning is not supported";
  const bool no_roi = info.roi.x_offset == 0 && info.roi.y_offset == 0 &&
                      ((info.roi.width == 0 && info.roi.height == 0) ||
                       (info.roi.width == info.width && info.roi.height == info.height));
  if (!no_roi)
    return prefix + "a region of interest (roi) is not supported";
  if (rectified)
    return "";  // K, D and R describe the raw camera: not used

  if (info.K[6] != 0.0 || info.K[7] != 0.0 || info.K[8] != 1.0)
    return prefix + "camera matrix K's last row is not [0 0 1] (an uncalibrated camera has K = 0)";
  if (!(info.K[0] > 0.0) || !(info.K[4] > 0.0))
    return prefix + "camera matrix K has a zero focal length: cannot rectify";
  // R is a rotation: R R^T = I and det R = 1 (a calibration has them to about 1e-6).
  double worst = 0.0;
  for (int row = 0; row < 3; ++row)
    for (int col = 0; col < 3; ++col)
    {
      double dot = 0.0;
      for (int k = 0; k < 3; ++k)
        dot += info.R[3 * row + k] * info.R[3 * col + k];
      worst = std::max(worst, std::fabs(dot - (row == col ? 1.0 : 0.0)));
    }
  const auto& R = info.R;
  const double det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
                     R[2] * (R[3] * R[7] - R[4] * R[6]);
  if (worst > 1e-3 || det < 0.0)
    return prefix + "rectification R is not a rotation (an uncalibrated camera has R = 0)";
  const bool distorted = std::any_of(info.D.begin(), info.D.end(), [](double k) { return k != 0.0; });
  if (!distorted)
    return "";
  if (info.distortion_model != "plumb_bob" && info.distortion_model != "rational_polynomial")
    return prefix + "distortion model '" + info.distortion_model +
           "' is not supported (plumb_bob, rational_polynomial)";
  const std::size_t n = info.D.size();
  if (n != 4 && n != 5 && n != 8 && n != 12 && n != 14)
  {
    std::ostringstream why;
    why << prefix << n << " distortion coefficients (OpenCV takes 4, 5, 8, 12 or 14)";
    return why.str();
  }
  return "";
}

std::string checkRectifiedPair(const sensor_msgs::CameraInfo& left, const sensor_msgs::CameraInfo& right)
{
  // P = [fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0]: indices 0 (fx), 5 (fy), 6 (cy).
  if (left.P[0] != right.P[0] || left.P[5] != right.P[5] || left.P[6] != right.P[6])
  {
    std::ostringstream why;
    why << "left and right projections P differ (fx " << left.P[0] << " vs " << right.P[0] << ", fy "
        << left.P[5] << " vs " << right.P[5] << ", cy " << left.P[6] << " vs " << right.P[6]
        << "): not a rectified stereo pair";
    return why.str();
  }
  return "";
}

uint32_t SeqGaps::add(const std::string& publisher, uint32_t seq)
{
  auto known = last_seq_.find(publisher);
  if (known == last_seq_.end())
  {
    if (last_seq_.size() >= kMaxPublishers)
      last_seq_.clear();
    last_seq_.emplace(publisher, seq);
    return 0;
  }
  const uint32_t last = known->second;
  known->second = seq;
  if (seq <= last || seq - last > kMaxGap)
    return 0;
  return seq - last - 1;
}

double stampSpread(const ros::Time& left_image, const ros::Time& right_image, const ros::Time& left_info,
                   const ros::Time& right_info)
{
  const double stamps[] = { left_image.toSec(), right_image.toSec(), left_info.toSec(), right_info.toSec() };
  const auto range = std::minmax_element(std::begin(stamps), std::end(stamps));
  return *range.second - *range.first;
}

}  // namespace softtrack
