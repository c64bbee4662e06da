// The dense cloud's checks of its input messages (include/softtrack/input_checks.h), case by case.
#include <cmath>
#include <limits>
#include <string>

#include <gtest/gtest.h>

#include "softtrack/input_checks.h"

namespace
{
const double kNaN = std::numeric_limits<double>::quiet_NaN();
const double kInf = std::numeric_limits<double>::infinity();

/// A calibrated 640x480 camera of a rectified pair (as the dVRK's camera_info).
sensor_msgs::CameraInfo goodInfo(bool right = false)
{
  sensor_msgs::CameraInfo info;
  info.header.frame_id = right ? "right_frame" : "left_frame";
  info.width = 640;
  info.height = 480;
  info.distortion_model = "plumb_bob";
  info.D = { -0.1, 0.01, 0.0, 0.0, 0.0 };
  info.K = { 500, 0, 319.5, 0, 500, 239.5, 0, 0, 1 };
  info.R = { 1, 0, 0, 0, 1, 0, 0, 0, 1 };
  info.P = { 500, 0, 319.5, right ? -2.5 : 0.0, 0, 500, 239.5, 0, 0, 0, 1, 0 };
  return info;
}

bool mentions(const std::string& reason, const std::string& what)
{
  return reason.find(what) != std::string::npos;
}

sensor_msgs::Image image(uint32_t width, uint32_t height, const std::string& encoding, uint32_t step,
                         std::size_t bytes)
{
  sensor_msgs::Image msg;
  msg.width = width;
  msg.height = height;
  msg.encoding = encoding;
  msg.step = step;
  msg.data.resize(bytes);
  return msg;
}
}  // namespace

TEST(CameraInfoChecks, AcceptsACalibratedCameraRawAndRectified)
{
  EXPECT_EQ(softtrack::checkCameraInfo(goodInfo(), false, "left"), "");
  EXPECT_EQ(softtrack::checkCameraInfo(goodInfo(true), true, "right"), "");
  auto rotated = goodInfo();  // a small rectifying rotation about y
  const double a = 0.01;
  rotated.R = { std::cos(a), 0, std::sin(a), 0, 1, 0, -std::sin(a), 0, std::cos(a) };
  EXPECT_EQ(softtrack::checkCameraInfo(rotated, false, "left"), "");
  auto undistorted = goodInfo();  // no distortion: any model name, any D size
  undistorted.distortion_model = "";
  undistorted.D.clear();
  EXPECT_EQ(softtrack::checkCameraInfo(undistorted, false, "left"), "");
  auto rational = goodInfo();
  rational.distortion_model = "rational_polynomial";
  rational.D = { 0.1, 0, 0, 0, 0, 0, 0, 0 };
  EXPECT_EQ(softtrack::checkCameraInfo(rational, false, "left"), "");
}

TEST(CameraInfoChecks, RefusesNonFiniteValuesAnywhere)
{
  for (const char* matrix : { "K", "D", "R", "P" })
    for (double bad : { kNaN, kInf, -kInf })
    {
      auto info = goodInfo();
      if (std::string(matrix) == "K")
        info.K[4] = bad;
      else if (std::string(matrix) == "D")
        info.D[2] = bad;
      else if (std::string(matrix) == "R")
        info.R[8] = bad;
      else
        info.P[1] = bad;
      // Non-finite values are refused even where rectified input does not use them.
      for (bool rectified : { false, true })
      {
        const std::string why = softtrack::checkCameraInfo(info, rectified, "left");
        EXPECT_TRUE(mentions(why, "non-finite value " + std::string(matrix))) << matrix << " " << bad << ": " << why;
        EXPECT_TRUE(mentions(why, "left camera_info")) << why;
      }
    }
}

TEST(CameraInfoChecks, RefusesAnUncalibratedCamera)
{
  auto zero = goodInfo();
  zero.K.fill(0.0);
  zero.R.fill(0.0);
  zero.P.fill(0.0);
  zero.D.clear();
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(zero, false, "left"), "P's last row"));
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(zero, true, "left"), "P's last row"));
  auto zero_k = goodInfo();
  zero_k.K.fill(0.0);
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(zero_k, false, "left"), "K's last row"));
  EXPECT_EQ(softtrack::checkCameraInfo(zero_k, true, "left"), "");  // rectified input: K unused
  auto zero_focal = goodInfo();
  zero_focal.K[0] = 0.0;
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(zero_focal, false, "left"), "zero focal length"));
  auto zero_r = goodInfo();
  zero_r.R.fill(0.0);
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(zero_r, false, "left"), "not a rotation"));
  auto mirrored = goodInfo();
  mirrored.R[0] = -1.0;  // orthonormal, but a reflection
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(mirrored, false, "left"), "not a rotation"));
}

TEST(CameraInfoChecks, RefusesAProjectionThatIsNoCamera)
{
  // P = [fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0] is the rectified image's camera, raw or rectified input:
  // fx = fy = 0 rectified to an all-black image, a negative fx mirrored it.
  struct Case
  {
    const char* what;
    int index;
    double value;
  };
  for (const Case& c : { Case{ "zero fx", 0, 0.0 }, Case{ "negative fx", 0, -500.0 }, Case{ "zero fy", 5, 0.0 },
                         Case{ "negative fy", 5, -500.0 }, Case{ "cx left of the image", 2, -0.5 },
                         Case{ "cx at the width", 2, 640.0 }, Case{ "cx far right", 2, 1e6 },
                         Case{ "cy above the image", 6, -1.0 }, Case{ "cy at the height", 6, 480.0 } })
    for (bool rectified : { false, true })
      for (bool right : { false, true })
      {
        auto info = goodInfo(right);
        info.P[c.index] = c.value;
        const std::string why = softtrack::checkCameraInfo(info, rectified, right ? "right" : "left");
        EXPECT_TRUE(mentions(why, "projection P")) << c.what << (rectified ? " rectified" : " raw") << ": '"
                                                    << why << "'";
        EXPECT_TRUE(mentions(why, right ? "right camera_info" : "left camera_info")) << why;
      }
  auto both_zero = goodInfo();  // the case as it came: fx = fy = 0, the rest a calibration
  both_zero.P[0] = both_zero.P[5] = 0.0;
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(both_zero, true, "left"), "focal length"));
  auto off = goodInfo();
  off.P[2] = 700.0;
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(off, true, "left"), "principal point"));
  // the principal point anywhere in the image is a camera (the edges included)
  for (double cx : { 0.0, 639.9 })
    for (double cy : { 0.0, 479.9 })
    {
      auto edge = goodInfo();
      edge.P[2] = cx;
      edge.P[6] = cy;
      EXPECT_EQ(softtrack::checkCameraInfo(edge, false, "left"), "") << cx << ", " << cy;
    }
  // a camera_info without a size is refused as a size mismatch by the nodelet, not here
  auto no_size = goodInfo();
  no_size.width = no_size.height = 0;
  EXPECT_EQ(softtrack::checkCameraInfo(no_size, true, "left"), "");
}

TEST(CameraInfoChecks, RefusesWhatRectificationCannotHandle)
{
  auto model = goodInfo();
  model.distortion_model = "equidistant";
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(model, false, "right"), "'equidistant' is not supported"));
  EXPECT_EQ(softtrack::checkCameraInfo(model, true, "right"), "");  // rectified input: D unused
  auto three = goodInfo();
  three.D = { 0.1, 0.0, 0.0 };
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(three, false, "left"), "3 distortion coefficients"));
  auto binned = goodInfo();
  binned.binning_x = 2;
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(binned, true, "left"), "binning"));
  auto roi = goodInfo();
  roi.roi.width = 320;
  roi.roi.height = 240;
  EXPECT_TRUE(mentions(softtrack::checkCameraInfo(roi, true, "left"), "roi"));
  auto full_roi = goodInfo();
  full_roi.roi.width = 640;
  full_roi.roi.height = 480;
  EXPECT_EQ(softtrack::checkCameraInfo(full_roi, true, "left"), "");
}

TEST(CameraInfoChecks, RectifiedPairNeedsEqualFocalLengthsAndRows)
{
  EXPECT_EQ(softtrack::checkRectifiedPair(goodInfo(), goodInfo(true)), "");
  auto other_fy = goodInfo(true);
  other_fy.P[5] = 501;
  EXPECT_NE(softtrack::checkRectifiedPair(goodInfo(), other_fy), "");
  auto other_cy = goodInfo(true);
  other_cy.P[6] = 240;
  EXPECT_NE(softtrack::checkRectifiedPair(goodInfo(), other_cy), "");
  auto nan_fx = goodInfo();
  nan_fx.P[0] = kNaN;  // NaN == NaN is false: a pair of NaNs is no pair either
  EXPECT_NE(softtrack::checkRectifiedPair(nan_fx, nan_fx), "");
}

TEST(ImageLayoutChecks, StepAndDataMustHoldTheImage)
{
  EXPECT_EQ(softtrack::checkImageLayout(image(4, 3, "bgr8", 12, 36)), "");
  EXPECT_EQ(softtrack::checkImageLayout(image(4, 3, "bgr8", 16, 48)), "");  // padded rows
  EXPECT_EQ(softtrack::checkImageLayout(image(5, 3, "mono8", 5, 15)), "");   // odd size
  EXPECT_TRUE(mentions(softtrack::checkImageLayout(image(4, 3, "bgr8", 11, 36)), "step 11"));
  EXPECT_NE(softtrack::checkImageLayout(image(4, 3, "bgr8", 12, 35)), "");  // truncated
  EXPECT_NE(softtrack::checkImageLayout(image(4, 3, "mono16", 4, 12)), "");  // 2 bytes a pixel
  EXPECT_NE(softtrack::checkImageLayout(image(4, 3, "no such encoding", 12, 36)), "");
  // 2^31 x 3 bytes and 2^31 x 2^31 overflow 32 bits: the check must still refuse them.
  EXPECT_NE(softtrack::checkImageLayout(image(1u << 31, 2, "bgr8", 0, 16)), "");
  EXPECT_NE(softtrack::checkImageLayout(image(4, 1u << 31, "mono8", 1u << 31, 16)), "");
}

TEST(SeqGaps, CountsEachPublishersGapsOnItsOwn)
{
  softtrack::SeqGaps gaps;
  uint64_t lost = 0;
  // the camera at seq 1000.., a second publisher from 0, interleaved: nothing is lost
  for (uint32_t i = 0; i < 45; ++i)
  {
    lost += gaps.add("/camera", 1000 + i);
    lost += gaps.add("/intruder", i);
  }
  EXPECT_EQ(lost, 0u);
  EXPECT_EQ(gaps.add("/camera", 1045 + 3), 3u);  // three of the camera's own messages lost
  EXPECT_EQ(gaps.add("/intruder", 45), 0u);
  EXPECT_EQ(gaps.add("/camera", 5), 0u);    // restarted: its numbers start again
  EXPECT_EQ(gaps.add("/camera", 7), 1u);
  EXPECT_EQ(gaps.add("/camera", 7), 0u);    // a repeat
  EXPECT_EQ(gaps.add("/camera", 7 + softtrack::SeqGaps::kMaxGap + 1), 0u);  // no count of lost messages
  EXPECT_EQ(gaps.add("", 10), 0u);  // no connection header (an in-process publisher)
  EXPECT_EQ(gaps.add("", 12), 1u);
}

TEST(SeqGaps, ForgetsPublishersBeyondItsBound)
{
  softtrack::SeqGaps gaps;
  for (uint32_t i = 0; i < 10 * softtrack::SeqGaps::kMaxPublishers; ++i)
    EXPECT_EQ(gaps.add("/anonymous_" + std::to_string(i), 500), 0u);
  EXPECT_EQ(gaps.add("/camera", 1), 0u);
  EXPECT_EQ(gaps.add("/camera", 3), 1u);
}

TEST(StampChecks, SpreadOfTheFourStamps)
{
  const ros::Time t(100, 0);
  EXPECT_DOUBLE_EQ(softtrack::stampSpread(t, t, t, t), 0.0);
  EXPECT_NEAR(softtrack::stampSpread(t, t + ros::Duration(0.003), t, t + ros::Duration(0.003)), 0.003, 1e-6);
  EXPECT_NEAR(softtrack::stampSpread(t, t, ros::Time(90, 0), t), 10.0, 1e-6);
}

int main(int argc, char** argv)
{
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
