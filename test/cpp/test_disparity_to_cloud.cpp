// gtest of the dense-cloud core (include/softtrack/disparity_to_cloud.h): geometry, the point layout
// shared with PCL, known planes, the matchers on a synthetic shift, and the real SurgT pair 0000.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include "softtrack/DenseCloudConfig.h"
#include "softtrack/disparity_to_cloud.h"

namespace
{
using softtrack::StereoGeometry;

/// A rectified pair's projection matrices: focal f, principal point (cx, cy), baseline b.
void projections(double f, double cx, double cy, double b, cv::Matx34d& left, cv::Matx34d& right)
{
  left = cv::Matx34d(f, 0, cx, 0, 0, f, cy, 0, 0, 0, 1, 0);
  right = cv::Matx34d(f, 0, cx, -f * b, 0, f, cy, 0, 0, 0, 1, 0);
}

/// A cloud in PCL's PointXYZRGB layout filled by the core.
pcl::PointCloud<pcl::PointXYZRGB> cloudOf(const cv::Mat& disparity16, const cv::Mat& color,
                                          const StereoGeometry& geometry, std::size_t& valid)
{
  pcl::PointCloud<pcl::PointXYZRGB> cloud(disparity16.cols, disparity16.rows);
  softtrack::PointLayout layout;
  layout.data = reinterpret_cast<uint8_t*>(cloud.points.data());
  layout.point_step = sizeof(pcl::PointXYZRGB);
  layout.row_step = sizeof(pcl::PointXYZRGB) * disparity16.cols;
  layout.xyz_offset = offsetof(pcl::PointXYZRGB, x);
  layout.rgb_offset = offsetof(pcl::PointXYZRGB, rgb);
  valid = softtrack::disparityToCloud(disparity16, 0, color, softtrack::ColorOrder::BGR, geometry, layout);
  return cloud;
}

/// Random texture (blurred noise), the kind of surface block matching needs.
cv::Mat texture(cv::Size size, int seed)
{
  cv::Mat noise(size, CV_8UC1);
  cv::RNG rng(seed);
  rng.fill(noise, cv::RNG::UNIFORM, 0, 256);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.0);
  cv::normalize(noise, noise, 0, 255, cv::NORM_MINMAX);
  return noise;
}

/// The repository's folder: the workspace may link the package's files one by one, so follow
/// package.xml's link (the data lives next to the repository, not next to the workspace).
std::string repositoryRoot()
{
  const std::string package_xml = std::string(SOFTTRACK_SOURCE_DIR) + "/package.xml";
  char* resolved = realpath(package_xml.c_str(), nullptr);
  if (resolved == nullptr)
    return SOFTTRACK_SOURCE_DIR;
  std::string root(resolved);
  free(resolved);
  return root.substr(0, root.rfind('/'));
}

/// Median of the valid disparities (pixels) in columns >= first_column.
double medianDisparity(const cv::Mat& disparity16, int16_t invalid, int first_column, double& valid_fraction)
{
  std::vector<double> values;
  std::size_t total = 0;
  for (int v = 0; v < disparity16.rows; ++v)
    for (int u = first_column; u < disparity16.cols; ++u, ++total)
      if (disparity16.at<int16_t>(v, u) >= invalid)
        values.push_back(disparity16.at<int16_t>(v, u) / 16.0);
  valid_fraction = static_cast<double>(values.size()) / total;
  if (values.empty())
    return NAN;
  std::nth_element(values.begin(), values.begin() + values.size() / 2, values.end());
  return values[values.size() / 2];
}
/// A textured pair where right(x) = left(x + shift): a fronto-parallel plane at that disparity.
void shiftedPair(int shift, cv::Size size, int seed, cv::Mat& left, cv::Mat& right)
{
  const cv::Mat wide = texture(cv::Size(size.width + shift, size.height), seed);
  left = wide(cv::Rect(0, 0, size.width, size.height)).clone();
  right = wide(cv::Rect(shift, 0, size.width, size.height)).clone();
}

/// Settings of the matcher tests: 32 disparities, the smallest block each algorithm does well with.
softtrack::MatcherSettings smallRangeSettings(softtrack::MatcherSettings::Algorithm algorithm)
{
  softtrack::MatcherSettings settings;
  settings.algorithm = algorithm;
  settings.num_disparities = 32;
  settings.block_size = algorithm == softtrack::MatcherSettings::BM ? 9 : 5;
  return settings;
}
}  // namespace

TEST(StereoGeometry, FromProjectionsAndChecks)
{
  cv::Matx34d left, right;
  projections(500.0, 320.0, 240.0, 0.005, left, right);
  right(0, 2) = 318.0;
  const StereoGeometry g = softtrack::geometryFromProjections(left, right);
  EXPECT_DOUBLE_EQ(g.fx, 500.0);
  EXPECT_DOUBLE_EQ(g.fy, 500.0);
  EXPECT_NEAR(g.baseline, 0.005, 1e-12);
  EXPECT_DOUBLE_EQ(g.delta_cx, 2.0);
  EXPECT_EQ(softtrack::checkStereoGeometry(g), "");

  StereoGeometry no_focal = g;
  no_focal.fx = 0.0;
  EXPECT_NE(softtrack::checkStereoGeometry(no_focal).find("focal"), std::string::npos);
  StereoGeometry no_baseline = g;
  no_baseline.baseline = 0.0;
  EXPECT_NE(softtrack::checkStereoGeometry(no_baseline).find("baseline"), std::string::npos);
  // A right camera without focal length gives no baseline rather than a division by zero.
  right(0, 0) = 0.0;
  EXPECT_NE(softtrack::checkStereoGeometry(softtrack::geometryFromProjections(left, right)), "");
}

TEST(StereoGeometry, DownsampleKeepsBaselineAndPixelCentres)
{
  cv::Matx34d left, right;
  projections(1120.0, 642.0, 520.0, 0.004, left, right);
  const StereoGeometry half = softtrack::geometryFromProjections(softtrack::downsampleProjection(left, 2),
                                                                 softtrack::downsampleProjection(right, 2));
  EXPECT_DOUBLE_EQ(half.fx, 560.0);
  EXPECT_DOUBLE_EQ(half.cx, (642.0 + 0.5) / 2 - 0.5);
  EXPECT_DOUBLE_EQ(half.cy, (520.0 + 0.5) / 2 - 0.5);
  EXPECT_NEAR(half.baseline, 0.004, 1e-12);
  EXPECT_EQ(softtrack::downsampledSize(cv::Size(1280, 720), 2), cv::Size(640, 360));
}

TEST(DisparityToCloud, FrontoParallelPlaneInPclLayout)
{
  StereoGeometry g;
  g.fx = g.fy = 500.0;
  g.cx = 160.0;
  g.cy = 120.0;
  g.baseline = 0.005;
  cv::Mat disparity16(240, 320, CV_16SC1, cv::Scalar(20 * 16));  // 20 px everywhere
  disparity16(cv::Rect(0, 0, 10, 240)).setTo(-16);                 // no match at the left border
  cv::Mat color(240, 320, CV_8UC3, cv::Scalar(10, 20, 30));       // b, g, r
  std::size_t valid = 0;
  const pcl::PointCloud<pcl::PointXYZRGB> cloud = cloudOf(disparity16, color, g, valid);

  EXPECT_EQ(valid, 310u * 240u);
  ASSERT_TRUE(cloud.isOrganized());
  const double z = 500.0 * 0.005 / 20.0;  // 0.125 m
  const pcl::PointXYZRGB& corner = cloud.at(319, 239);
  EXPECT_NEAR(corner.z, z, 1e-6);
  EXPECT_NEAR(corner.x, (319 - 160.0) * z / 500.0, 1e-6);
  EXPECT_NEAR(corner.y, (239 - 120.0) * z / 500.0, 1e-6);
  EXPECT_EQ(corner.r, 30);
  EXPECT_EQ(corner.g, 20);
  EXPECT_EQ(corner.b, 10);
  EXPECT_TRUE(std::isnan(cloud.at(5, 100).x) && std::isnan(cloud.at(5, 100).z));
  EXPECT_EQ(cloud.at(5, 100).r, 30);  // colour stays, so the organized cloud is also an image
}

TEST(DisparityToCloud, TiltedPlaneWithPrincipalPointOffset)
{
  // Plane Z = z0 + slope * X seen by a rig whose right principal point is 3 px left of the left one.
  StereoGeometry g;
  g.fx = g.fy = 600.0;
  g.cx = 150.0;
  g.cy = 100.0;
  g.baseline = 0.0045;
  g.delta_cx = 3.0;
  const double z0 = 0.08, slope = 0.3;
  cv::Mat disparity16(200, 300, CV_16SC1);
  for (int v = 0; v < 200; ++v)
    for (int u = 0; u < 300; ++u)
    {
      const double z = z0 / (1.0 - slope * (u - g.cx) / g.fx);  // ray u meets the plane here
      disparity16.at<int16_t>(v, u) = static_cast<int16_t>(std::lround(16.0 * (g.fx * g.baseline / z + g.delta_cx)));
    }
  cv::Mat color(200, 300, CV_8UC3, cv::Scalar::all(0));
  std::size_t valid = 0;
  const pcl::PointCloud<pcl::PointXYZRGB> cloud = cloudOf(disparity16, color, g, valid);
  EXPECT_EQ(valid, 200u * 300u);
  double worst = 0.0;
  for (const auto& p : cloud.points)
    worst = std::max(worst, std::fabs(p.z - (z0 + slope * p.x)));
  // Disparity is quantized to 1/16 px: at ~34 px that is ~0.2 % of depth.
  EXPECT_LT(worst, 0.003 * 0.12);
}

TEST(DisparityToDepth, MatchesCloudDepth)
{
  StereoGeometry g;
  g.fx = g.fy = 400.0;
  g.baseline = 0.01;
  cv::Mat disparity16(2, 2, CV_16SC1, cv::Scalar(160));
  disparity16.at<int16_t>(0, 0) = -1;
  const cv::Mat depth = softtrack::disparityToDepth(disparity16, 0, g);
  EXPECT_TRUE(std::isnan(depth.at<float>(0, 0)));
  EXPECT_NEAR(depth.at<float>(1, 1), 400.0 * 0.01 / 10.0, 1e-6);
}

TEST(Matcher, RecoversAKnownShiftWithBothAlgorithms)
{
  const int shift = 12;
  cv::Mat left, right;
  shiftedPair(shift, cv::Size(320, 240), 7, left, right);
  for (auto algorithm : { softtrack::MatcherSettings::SGBM, softtrack::MatcherSettings::BM })
  {
    softtrack::DisparityMatcher matcher(smallRangeSettings(algorithm));
    cv::Mat disparity16;
    matcher.compute(left, right, disparity16);
    double valid_fraction = 0.0;
    const double median = medianDisparity(disparity16, matcher.invalidThreshold(), 40, valid_fraction);
    EXPECT_NEAR(median, shift, 0.1) << "algorithm " << algorithm;
    EXPECT_GT(valid_fraction, 0.8) << "algorithm " << algorithm;
  }
}

TEST(Matcher, StripesInThreadsMatchLikeOneCall)
{
  // the stripes see their neighbours' rows (the overlap): the result is one call's, up to the
  // few pixels where the speckle filter or the cost aggregation reached across a stripe border
  cv::Mat left, right;
  shiftedPair(10, cv::Size(320, 360), 11, left, right);
  for (auto algorithm : { softtrack::MatcherSettings::SGBM, softtrack::MatcherSettings::BM })
  {
    softtrack::MatcherSettings settings = smallRangeSettings(algorithm);
    softtrack::DisparityMatcher one(settings);
    settings.threads = 3;
    softtrack::DisparityMatcher striped(settings);
    cv::Mat a, b;
    one.compute(left, right, a);
    striped.compute(left, right, b);
    ASSERT_EQ(b.size(), a.size());
    ASSERT_EQ(b.type(), CV_16SC1);
    cv::Mat differ = cv::abs(a - b) > 16;  // more than one pixel of disparity apart
    EXPECT_LT(cv::countNonZero(differ), 0.005 * a.total()) << "algorithm " << algorithm;
  }
  softtrack::MatcherSettings many;
  many.threads = 1000;
  EXPECT_EQ(softtrack::normalizeMatcherSettings(many).threads, 16);
}

TEST(Matcher, NormalizesSettingsForOpenCV)
{
  softtrack::MatcherSettings s;
  s.algorithm = softtrack::MatcherSettings::BM;
  s.num_disparities = 50;
  s.block_size = 4;
  s.p1 = 100;
  s.p2 = 50;
  const softtrack::MatcherSettings n = softtrack::normalizeMatcherSettings(s);
  EXPECT_EQ(n.num_disparities, 64);
  EXPECT_EQ(n.block_size, 5);
  EXPECT_GT(n.p2, n.p1);
}

TEST(Rectification, IdentityCalibrationEqualsAreaDownsampling)
{
  // A rectified camera (D = 0, R = I, P = K): the maps only downsample, and the pixel-centre
  // convention of downsampleProjection matches INTER_AREA's.
  cv::Mat image = texture(cv::Size(320, 240), 3);
  cv::GaussianBlur(image, image, cv::Size(0, 0), 3.0);  // smooth: bilinear ~ area average
  const cv::Matx33d k(300, 0, 160, 0, 300, 120, 0, 0, 1);
  const cv::Matx34d p(300, 0, 160, 0, 0, 300, 120, 0, 0, 0, 1, 0);
  const softtrack::RectifyMaps maps = softtrack::buildRectifyMaps(
      k, cv::Mat::zeros(1, 5, CV_64F), cv::Matx33d::eye(), p, image.size(), 2);
  cv::Mat rectified(120, 160, CV_8UC1), downsampled(120, 160, CV_8UC1);
  softtrack::rectifyImage(image, maps, rectified);
  softtrack::downsampleImage(image, 2, downsampled);
  cv::Mat difference;
  cv::absdiff(rectified(cv::Rect(2, 2, 156, 116)), downsampled(cv::Rect(2, 2, 156, 116)), difference);
  EXPECT_LT(cv::mean(difference)[0], 1.5);
}

TEST(MatcherSettings, DefaultsAreTheDynamicReconfigureDefaults)
{
  // cfg/DenseCloud.cfg is what the nodelet starts with; the core's defaults (used by the tools and
  // the real-pair check) must be the same numbers.
  const softtrack::DenseCloudConfig cfg = softtrack::DenseCloudConfig::__getDefault__();
  const softtrack::MatcherSettings core;
  EXPECT_EQ(cfg.stereo_algorithm, static_cast<int>(core.algorithm));
  EXPECT_EQ(cfg.sgbm_mode, core.sgbm_mode);
  EXPECT_EQ(cfg.min_disparity, core.min_disparity);
  EXPECT_EQ(cfg.disparity_range, core.num_disparities);
  EXPECT_EQ(cfg.block_size, core.block_size);
  EXPECT_EQ(cfg.P1, core.p1);
  EXPECT_EQ(cfg.P2, core.p2);
  EXPECT_EQ(cfg.disp12_max_diff, core.disp12_max_diff);
  EXPECT_EQ(cfg.prefilter_cap, core.prefilter_cap);
  EXPECT_EQ(cfg.prefilter_size, core.prefilter_size);
  EXPECT_EQ(cfg.texture_threshold, core.texture_threshold);
  EXPECT_EQ(cfg.uniqueness_ratio, core.uniqueness_ratio);
  EXPECT_EQ(cfg.speckle_size, core.speckle_window_size);
  EXPECT_EQ(cfg.speckle_range, core.speckle_range);
}

TEST(FrameId, LeadingSlashesStripped)
{
  EXPECT_EQ(softtrack::stripLeadingSlashes("/jhu_daVinci/left"), "jhu_daVinci/left");
  EXPECT_EQ(softtrack::stripLeadingSlashes("//a/b"), "a/b");
  EXPECT_EQ(softtrack::stripLeadingSlashes("left_optical"), "left_optical");
  EXPECT_EQ(softtrack::stripLeadingSlashes("/"), "");
}

TEST(RealPair, SurgtPair0000AgainstReferenceDisparity)
{
  // The matcher path of the nodelet (~rectified true, downsampling 2, default settings) on a real
  // in-vivo pair. The reference is an estimate: the figures are printed, the bounds are loose sanity.
  const char* env = std::getenv("SOFTTRACK_DATA");
  const std::string data = env ? env : repositoryRoot() + "/../shared/data";
  const std::string dir = data + "/surgt_stereo/";
  const cv::Mat left = cv::imread(dir + "left/0000.png", cv::IMREAD_COLOR);
  const cv::Mat right = cv::imread(dir + "right/0000.png", cv::IMREAD_COLOR);
  const cv::Mat reference = cv::imread(dir + "left_disp_rect.png", cv::IMREAD_UNCHANGED);
  if (left.empty() || right.empty() || reference.empty())
    GTEST_SKIP() << "SurgT data not found under " << dir << " (set SOFTTRACK_DATA)";
  for (int factor : { 2, 1 })
  {
    softtrack::MatcherSettings settings;  // defaults = the nodelet's dynamic_reconfigure defaults
    settings.num_disparities = 128 / factor;  // the scene spans up to ~111 px at full resolution
    const cv::Size size = softtrack::downsampledSize(left.size(), factor);
    cv::Mat left_small(size, CV_8UC3), right_small(size, CV_8UC3), left_gray, right_gray, disparity16;
    softtrack::downsampleImage(left, factor, left_small);
    softtrack::downsampleImage(right, factor, right_small);
    cv::cvtColor(left_small, left_gray, cv::COLOR_BGR2GRAY);
    cv::cvtColor(right_small, right_gray, cv::COLOR_BGR2GRAY);
    softtrack::DisparityMatcher matcher(settings);
    matcher.compute(left_gray, right_gray, disparity16);
    const softtrack::DisparityErrors e =
        softtrack::compareDisparity(disparity16, matcher.invalidThreshold(), factor, reference, 3.0);
    std::printf("[surgt 0000] factor %d, %d disparities: end-point error %.2f px (median %.2f px), "
                "bad-3px %.1f %%, coverage %.1f %% of %zu reference pixels\n",
                factor, settings.num_disparities, e.end_point_error, e.median_error,
                100.0 * e.bad_rate, 100.0 * e.coverage, e.reference_pixels);
    // The reference has many isolated outliers (dark speckles of small disparity), which dominate
    // the mean end-point error; the median is the sanity bound (a wrong scale, sign or row offset
    // gives several pixels).
    EXPECT_LT(e.median_error, 2.0);
    EXPECT_GT(e.coverage, 0.5);
  }
}

int main(int argc, char** argv)
{
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
