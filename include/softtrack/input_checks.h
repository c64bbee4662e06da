// Checks of the dense cloud's input messages: each returns why a message cannot be used, or "" if
// it can. No ROS node code here, only messages, so that gtests cover every case without a master.
#pragma once

#include <cstdint>
#include <map>
#include <string>

#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>

namespace softtrack
{

/// Why `image` (of a supported 8-bit encoding) cannot be read as width x height pixels: a step
/// shorter than a row, or data shorter than step x height (cv_bridge trusts both and would read
/// past the buffer's end). "" if it can.
std::string checkImageLayout(const sensor_msgs::Image& image);

/// Why `info` is not a usable calibration, or "". `side` names the camera in the reason ("left").
/// Always: every K, D, R, P value finite; P's last row [0 0 1 0], its fx, fy > 0 and its principal
/// point inside the image (when the size is given); no binning; no ROI (or the whole image). For raw
/// input (`rectified` false), also what rectification needs: K's last row [0 0 1] with fx, fy > 0;
/// R a rotation; a distortion model and D size OpenCV undistorts
/// (plumb_bob or rational_polynomial with 4, 5, 8, 12 or 14 coefficients; any model when D is 0).
std::string checkCameraInfo(const sensor_msgs::CameraInfo& info, bool rectified, const std::string& side);

/// Why two camera_info messages are not a rectified stereo pair (equal fx, fy, cy in P), or "".
std::string checkRectifiedPair(const sensor_msgs::CameraInfo& left, const sensor_msgs::CameraInfo& right);

/// Messages lost between their publishers and a callback, from gaps in header.seq. Each publisher
/// numbers its own messages (roscpp and rospy alike), so the numbers of two publishers on one topic
/// interleave: counted as one sequence, every switch between them looked like hundreds lost (990 from
/// about 45 injected messages). Kept per publisher (the connection header's callerid).
class SeqGaps
{
public:
  /// How many of `publisher`'s messages are missing just before this one numbered `seq`: 0 for its
  /// first message, for a repeated or smaller seq (a restarted publisher) and for a jump of more than
  /// kMaxGap (a number that cannot be a count of lost messages).
  uint32_t add(const std::string& publisher, uint32_t seq);

  static constexpr uint32_t kMaxGap = 100000;
  /// Publishers remembered; beyond, all are forgotten (each then costs at most one gap uncounted).
  static constexpr std::size_t kMaxPublishers = 64;

private:
  std::map<std::string, uint32_t> last_seq_;
};

/// Largest difference between the stamps of the four messages of a stereo set, seconds.
double stampSpread(const ros::Time& left_image, const ros::Time& right_image, const ros::Time& left_info,
                   const ros::Time& right_info);

}  // namespace softtrack
