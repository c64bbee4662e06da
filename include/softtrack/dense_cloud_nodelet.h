// softtrack/DenseCloudNodelet: rectified stereo pair -> organized XYZRGB cloud (see docs/dense_cloud.md).
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include <boost/shared_ptr.hpp>
#include <boost/weak_ptr.hpp>
#include <diagnostic_updater/diagnostic_updater.h>
#include <dynamic_reconfigure/server.h>
#include <image_geometry/stereo_camera_model.h>
#include <image_transport/image_transport.h>
#include <image_transport/subscriber_filter.h>
#include <message_filters/subscriber.h>
#include <message_filters/sync_policies/approximate_time.h>
#include <message_filters/sync_policies/exact_time.h>
#include <message_filters/synchronizer.h>
#include <nodelet/nodelet.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>

#include "softtrack/DenseCloudConfig.h"
#include "softtrack/disparity_to_cloud.h"
#include "softtrack/input_checks.h"
#include "softtrack/matching_process.h"

namespace softtrack
{

class DenseCloudNodelet : public nodelet::Nodelet
{
public:
  DenseCloudNodelet() = default;
  ~DenseCloudNodelet() override;

private:
  using Image = sensor_msgs::Image;
  using CameraInfo = sensor_msgs::CameraInfo;
  using ApproximatePolicy =
      message_filters::sync_policies::ApproximateTime<Image, Image, CameraInfo, CameraInfo>;
  using ExactPolicy = message_filters::sync_policies::ExactTime<Image, Image, CameraInfo, CameraInfo>;
  /// The left image with its own camera_info: one camera stamps both alike (as image_proc assumes).
  using LeftPolicy = message_filters::sync_policies::ExactTime<Image, CameraInfo>;

  void onInit() override;
  /// Subscribe to the inputs while any output has a subscriber, unsubscribe otherwise.
  void connectCallback();
  /// A fresh synchronizer (no queued messages); the caller holds sync_mutex_ (or is onInit).
  void resetSynchronizer();
  /// Every input message: counted, then given to the synchronizer (input 0 left image, 1 right
  /// image, 2 left camera_info, 3 right camera_info; `publisher` its node, "" when unknown); a stamp
  /// older than that input's previous one resets the synchronizer first.
  template <int Input, class Message>
  void onInput(const boost::shared_ptr<const Message>& msg, const std::string& publisher);
  /// The left synchronizer's callback (under sync_mutex_): queues the pair for onLeftPair.
  void leftPairCallback(const sensor_msgs::ImageConstPtr& image, const sensor_msgs::CameraInfoConstPtr& info);
  /// A left image and its camera_info: rectified and published at once, in the callback's thread,
  /// without waiting for the right image (the tracker needs only this one).
  void onLeftPair(const sensor_msgs::ImageConstPtr& image, const sensor_msgs::CameraInfoConstPtr& info);
  /// The left image rectified at the working resolution, as both paths use it.
  struct LeftRect
  {
    boost::weak_ptr<const Image> source;  // which input it came from (not kept alive by the cache)
    int factor = 0;
    sensor_msgs::ImagePtr msg;  // read only once made
    cv::Mat image;              // shares msg's buffer
    cv::Matx34d projection;     // of the rectified, downsampled left camera
    bool published = false;
  };
  /// Why a left image cannot be rectified: a drop reason (as drop() counts them) and its detail.
  struct Refusal
  {
    std::string reason, detail;
  };
  /// The rectified left image of `image` at `factor`, from the cache or made now (and cached);
  /// nullptr with `refusal` set when the image or its camera_info is unusable. Caller holds
  /// left_mutex_; the pointer is valid until the lock is released.
  LeftRect* leftRect(const sensor_msgs::ImageConstPtr& image, const sensor_msgs::CameraInfoConstPtr& info,
                     int factor, Refusal& refusal);
  /// Publishes `left` (image and/or camera_info) unless it was already; false, not published, when
  /// it is older than the last one out. Caller holds left_mutex_.
  bool publishLeft(LeftRect& left, bool want_image, bool want_info);
  void stereoCallback(const sensor_msgs::ImageConstPtr& left_image,
                      const sensor_msgs::ImageConstPtr& right_image,
                      const sensor_msgs::CameraInfoConstPtr& left_info,
                      const sensor_msgs::CameraInfoConstPtr& right_info);
  /// The worker thread: always processes the newest synchronized set.
  void processingLoop();
  void processPair(const sensor_msgs::ImageConstPtr& left_image,
                   const sensor_msgs::ImageConstPtr& right_image,
                   const sensor_msgs::CameraInfoConstPtr& left_info,
                   const sensor_msgs::CameraInfoConstPtr& right_info);
  void configCallback(DenseCloudConfig& config, uint32_t level);
  /// Periodic check that inputs which arrive also form synchronized sets.
  void checkSynchronization(const ros::WallTimerEvent& event);
  void diagnose(diagnostic_updater::DiagnosticStatusWrapper& status);
  /// Count a dropped pair under `reason` and log `detail` (throttled per reason).
  void drop(const std::string& reason, const std::string& detail, int pairs = 1);
  /// True at most once every kErrorThrottleSeconds per `key` (a drop reason or an event).
  bool shouldLog(const std::string& key);

  // Parameters read once at start.
  bool rectified_input_ = false;
  bool approximate_sync_ = true;
  double max_stamp_difference_ = 0.02;
  double inter_message_lower_bound_ = 0.02;
  int queue_size_ = 5;
  int sync_queue_size_ = 10;
  double sync_check_period_ = 5.0;
  int matching_nice_ = MatchingProcess::kDefaultGroupNice;
  bool matching_idle_ = true;
  int matching_threads_ = 2;  ///< stripes matched in parallel by the matching thread's own threads
  bool use_matching_process_ = true;  ///< SGBM in softtrack_stereo_matcher, a child process
  std::string matcher_executable_;

  // ROS interfaces.
  std::shared_ptr<image_transport::ImageTransport> image_transport_;
  image_transport::SubscriberFilter left_image_sub_, right_image_sub_;  // a transport other than raw
  // the raw transport (the default) directly: its message events name the publisher
  message_filters::Subscriber<Image> left_raw_sub_, right_raw_sub_;
  message_filters::Subscriber<CameraInfo> left_info_sub_, right_info_sub_;
  std::shared_ptr<message_filters::Synchronizer<ApproximatePolicy>> approximate_sync_filter_;
  std::shared_ptr<message_filters::Synchronizer<ExactPolicy>> exact_sync_filter_;
  std::shared_ptr<message_filters::Synchronizer<LeftPolicy>> left_sync_filter_;
  std::mutex sync_mutex_;  // the synchronizers, their inputs' last stamps, left_ready_
  std::vector<std::pair<sensor_msgs::ImageConstPtr, sensor_msgs::CameraInfoConstPtr>> left_ready_;
  std::array<ros::Time, 4> last_input_stamps_;
  static constexpr const char* kInputNames[4] = { "left/image_raw", "right/image_raw", "left/camera_info",
                                                  "right/camera_info" };
  std::mutex connect_mutex_;
  std::atomic<bool> subscribed_{ false };
  ros::Publisher points_pub_, left_info_pub_, disparity_pub_;
  image_transport::Publisher left_image_pub_;
  std::shared_ptr<dynamic_reconfigure::Server<DenseCloudConfig>> reconfigure_server_;
  boost::recursive_mutex reconfigure_mutex_;
  std::shared_ptr<diagnostic_updater::Updater> updater_;
  ros::WallTimer sync_timer_, diagnostic_timer_;

  // The newest synchronized set not yet processed (a newer one replaces it: counted as "busy").
  struct StereoSet
  {
    sensor_msgs::ImageConstPtr left_image, right_image;
    sensor_msgs::CameraInfoConstPtr left_info, right_info;
  };
  std::mutex pending_mutex_;
  std::condition_variable pending_ready_;
  StereoSet pending_;
  bool shutting_down_ = false;
  std::thread worker_;

  // Second stage: stereo matching of the newest rectified pair (a newer one replaces it: "busy").
  // The first stage (checks, rectification, the rectified image out) runs for every pair, so the
  // tracker gets every frame however slow matching is.
  struct MatchJob
  {
    std_msgs::Header header;
    sensor_msgs::ImagePtr left_rect_msg;  // published already; read only from here on
    cv::Mat left_rect, right_rect;        // left_rect shares left_rect_msg's buffer
    ColorOrder left_order;
    StereoGeometry geometry;
    bool want_points = false, want_disparity = false;
    std::chrono::steady_clock::time_point start;
  };
  void matchingLoop();
  void matchAndPublish(MatchJob& job);
  std::mutex match_mutex_;
  std::condition_variable match_ready_;
  std::unique_ptr<MatchJob> match_pending_;
  std::thread match_worker_;

  // Matching state, used by the worker thread only (OpenCV matchers are not thread-safe).
  std::mutex config_mutex_;
  MatcherSettings matcher_settings_;
  int downsampling_factor_ = 2;
  bool matcher_dirty_ = true;
  std::unique_ptr<DisparityMatcher> matcher_;  ///< in-process matching (no matching process)
  std::unique_ptr<MatchingProcess> matching_process_;  ///< the child, driven by the matching thread
  void updateMatcherStats();  ///< the child's pid and starts, for diagnostics (matching thread)
  std::atomic<int> matcher_pid_{ 0 };
  std::atomic<uint64_t> matcher_starts_{ 0 };
  std::atomic<bool> matching_fell_back_{ false };  ///< the child could not start: matching stays here
  // The left path (callback threads) and the stereo path (worker thread) share the left image's
  // rectification: its maps, the last few rectified images, the last stamp published.
  std::mutex left_mutex_;
  sensor_msgs::CameraInfo left_maps_info_;
  int left_maps_factor_ = 0;
  RectifyMaps left_maps_;
  std::deque<LeftRect> left_cache_;
  ros::Time last_left_published_;
  // The right image's maps (worker thread only).
  sensor_msgs::CameraInfo right_maps_info_;
  int right_maps_factor_ = 0;
  RectifyMaps right_maps_;

  // Statistics for diagnostics.
  std::mutex stats_mutex_;
  std::array<std::atomic<uint64_t>, 4> received_{};  // per input, as onInput numbers them
  std::array<std::atomic<uint64_t>, 4> lost_before_callback_{};  // header.seq gaps, per input
  std::array<SeqGaps, 4> seq_gaps_;  // guarded by sync_mutex_
  uint64_t synchronizer_resets_ = 0;
  std::set<std::string> noted_frame_pairs_;  // left/right camera_info frame ids logged (worker thread)
  std::atomic<uint64_t> synchronized_sets_{ 0 };
  std::atomic<uint64_t> left_pairs_{ 0 };      // left image + camera_info pairs
  std::atomic<uint64_t> left_published_{ 0 };  // rectified left images published
  std::map<std::string, uint64_t> left_refused_by_reason_;  // under stats_mutex_
  uint64_t last_left_images_ = 0, last_right_images_ = 0, last_left_infos_ = 0,
           last_right_infos_ = 0, last_synchronized_sets_ = 0, last_left_pairs_ = 0;
  uint64_t processed_pairs_ = 0;
  std::map<std::string, uint64_t> drops_by_reason_;
  std::string last_drop_;
  static constexpr double kErrorThrottleSeconds = 5.0;
  std::mutex log_throttle_mutex_;
  std::map<std::string, ros::WallTime> last_logged_;
  double processing_ms_sum_ = 0.0;  // whole pair, checks to publish
  double matching_ms_sum_ = 0.0;    // the stereo matcher alone
  double last_valid_fraction_ = 0.0;
};

}  // namespace softtrack
