// Dense stereo core of softtrack: rectification maps at a working resolution, OpenCV block matching,
// and disparity -> organized XYZRGB points. Plain OpenCV, no ROS: the DenseCloud nodelet, the
// constraint-cloud nodelet, the gtests and the evaluation tool all use exactly this code.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/calib3d.hpp>

namespace softtrack
{

/// Pinhole geometry of a rectified stereo pair, as seen by the left camera (units of the baseline
/// are the units of the output points; ROS uses metres).
struct StereoGeometry
{
  double fx = 0.0;        ///< focal length along x, pixels
  double fy = 0.0;        ///< focal length along y, pixels
  double cx = 0.0;        ///< principal point of the left rectified image, pixels
  double cy = 0.0;
  double baseline = 0.0;  ///< distance between the optical centres (> 0)
  double delta_cx = 0.0;  ///< cx(left) - cx(right): disparity of a point at infinity, pixels
};

/// Why `geometry` cannot turn disparities into depth, or "" if it can.
std::string checkStereoGeometry(const StereoGeometry& geometry);

/// Stereo geometry of a rectified pair given its two 3x4 projection matrices (ROS CameraInfo.P:
/// P_right(0,3) = -fx * baseline).
StereoGeometry geometryFromProjections(const cv::Matx34d& left_projection,
                                       const cv::Matx34d& right_projection);

/// A projection matrix for the image downsampled by an integer `factor` (pixel centres kept:
/// c' = (c + 0.5) / factor - 0.5, as cv::INTER_AREA samples them).
cv::Matx34d downsampleProjection(const cv::Matx34d& projection, int factor);

/// Size of an image of `full_size` after downsampling by `factor` (integer division).
cv::Size downsampledSize(const cv::Size& full_size, int factor);

/// Remap tables that undistort and rectify a raw image straight into the rectified image at the
/// working resolution: one remap instead of rectify-then-resize.
struct RectifyMaps
{
  cv::Mat map1;  ///< CV_16SC2 fixed-point coordinates (fast cv::remap)
  cv::Mat map2;  ///< CV_16UC1 interpolation table
};

/// Build remap tables from the raw camera matrix K, distortion D (plumb_bob / rational), rectifying
/// rotation R and the rectified projection P (all as in CameraInfo), for an output downsampled
/// by `factor`.
RectifyMaps buildRectifyMaps(const cv::Matx33d& camera_matrix, const cv::Mat& distortion,
                             const cv::Matx33d& rectification, const cv::Matx34d& projection,
                             const cv::Size& full_size, int factor);

/// Rectify (and downsample) `raw` into `rectified`, which must already have the output size and
/// the raw image's type (it may wrap a message buffer: no reallocation).
void rectifyImage(const cv::Mat& raw, const RectifyMaps& maps, cv::Mat& rectified);

/// Downsample an already rectified image by `factor` into `downsampled` (preallocated, area
/// averaging); factor 1 copies.
void downsampleImage(const cv::Mat& image, int factor, cv::Mat& downsampled);

/// Block-matching settings (the names of OpenCV's StereoBM / StereoSGBM).
struct MatcherSettings
{
  enum Algorithm { BM = 0, SGBM = 1 };
  Algorithm algorithm = SGBM;
  int sgbm_mode = cv::StereoSGBM::MODE_SGBM_3WAY;  ///< MODE_SGBM, MODE_HH, MODE_SGBM_3WAY, MODE_HH4
  int min_disparity = 0;
  int num_disparities = 48;   ///< rounded up to a multiple of 16; 48 at half resolution of a
                              ///< dVRK-like rig (f 1000-1120 px, B 4.1-4.5 mm) reaches 47-50 mm
  int block_size = 5;         ///< odd; BM needs >= 5
  int p1 = 0;                 ///< SGBM smoothness penalties; 0 = 8 * block_size^2
  int p2 = 0;                 ///< 0 = 32 * block_size^2
  int disp12_max_diff = 1;    ///< left-right check tolerance, pixels; < 0 disables
  int prefilter_cap = 31;
  int prefilter_size = 9;     ///< BM only, odd 5..255
  int texture_threshold = 10; ///< BM only
  int uniqueness_ratio = 10;  ///< percent
  int speckle_window_size = 100;  ///< pixels; 0 disables the speckle filter
  int speckle_range = 2;      ///< disparity variation within a speckle, pixels
  /// Horizontal stripes matched in parallel, each by its own thread created by the caller (so they
  /// share the caller's lowered priority, which OpenCV's pool threads do not); 1 = one call to
  /// OpenCV, which then parallelizes with its own pool.
  int threads = 1;
};

/// `settings` made valid for OpenCV (odd sizes, multiples of 16, P2 > P1, ranges clamped).
MatcherSettings normalizeMatcherSettings(const MatcherSettings& settings);

/// Smallest fixed-point value (disparity * 16) of a valid disparity matched with `settings`.
inline int16_t invalidThreshold(const MatcherSettings& settings)
{
  return static_cast<int16_t>(settings.min_disparity * 16);
}

/// A stereo matcher for 8-bit single-channel rectified images. Not thread-safe (OpenCV keeps
/// scratch buffers in the matcher): one instance per thread.
class DisparityMatcher
{
public:
  explicit DisparityMatcher(const MatcherSettings& settings = MatcherSettings());

  /// Disparity of `left_gray` against `right_gray` (same size, CV_8UC1) as CV_16SC1 fixed point
  /// (disparity * 16); pixels without a match hold a value below invalidThreshold().
  void compute(const cv::Mat& left_gray, const cv::Mat& right_gray, cv::Mat& disparity16);

  /// Smallest fixed-point value of a valid disparity.
  int16_t invalidThreshold() const { return softtrack::invalidThreshold(settings_); }

  const MatcherSettings& settings() const { return settings_; }

  /// Rows each stripe gets beyond its own on both sides, so that block matching and the cost
  /// aggregation see the same neighbourhood as in one call (block_size/2 + SGBM's 3-way context).
  int stripeOverlap() const { return settings_.block_size + 16; }

private:
  MatcherSettings settings_;
  std::vector<cv::Ptr<cv::StereoMatcher>> matchers_;  ///< one per stripe (scratch buffers inside)
};

/// Byte layout of an organized point buffer (sensor_msgs/PointCloud2 data or a
/// pcl::PointCloud<pcl::PointXYZRGB>): x, y, z float32 consecutive at xyz_offset; rgb packed
/// as the bytes b, g, r, a at rgb_offset.
struct PointLayout
{
  uint8_t* data = nullptr;
  std::size_t point_step = 32;
  std::size_t row_step = 0;
  std::size_t xyz_offset = 0;
  std::size_t rgb_offset = 16;
};

/// Channel order of the colour image given to disparityToCloud.
enum class ColorOrder { BGR, RGB, MONO };

/// Fill an organized cloud (disparity16.rows x disparity16.cols points) from a fixed-point
/// disparity map and the rectified left image of the same size (CV_8UC3 or CV_8UC1).
/// Z = fx * baseline / (d - delta_cx), X = (u - cx) Z / fx, Y = (v - cy) Z / fy.
/// Points with d below `invalid_threshold` (or not in front of the camera) are NaN.
/// Returns the number of valid points.
std::size_t disparityToCloud(const cv::Mat& disparity16, int16_t invalid_threshold,
                             const cv::Mat& left_color, ColorOrder color_order,
                             const StereoGeometry& geometry, const PointLayout& out);

/// Output frame id: tf2 rejects the dVRK's leading '/', so strip every leading slash.
std::string stripLeadingSlashes(const std::string& frame_id);

/// Depth image (CV_32FC1, NaN where unknown) of a fixed-point disparity map.
cv::Mat disparityToDepth(const cv::Mat& disparity16, int16_t invalid_threshold,
                         const StereoGeometry& geometry);

/// Agreement of an estimated disparity map with a reference disparity map.
struct DisparityErrors
{
  std::size_t reference_pixels = 0;  ///< pixels with a reference disparity (> 0)
  std::size_t compared_pixels = 0;   ///< of those, pixels the estimate also has
  double end_point_error = 0.0;      ///< mean |estimate - reference| over compared pixels, px
  double median_error = 0.0;         ///< median |estimate - reference|, px (robust to outliers)
  double bad_rate = 0.0;             ///< fraction of compared pixels with error > bad_threshold
  double coverage = 0.0;             ///< compared_pixels / reference_pixels
};

/// Compare `disparity16` (fixed point, computed at 1/`factor` of the reference resolution) with a
/// full-resolution `reference` (CV_8UC1 or CV_16UC1 or CV_32FC1 in pixels, 0 = unknown): each
/// reference pixel takes the nearest estimated disparity, multiplied by `factor`.
DisparityErrors compareDisparity(const cv::Mat& disparity16, int16_t invalid_threshold, int factor,
                                 const cv::Mat& reference, double bad_threshold = 3.0);

}  // namespace softtrack
