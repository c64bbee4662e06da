// softtrack/DenseCloudNodelet: a stereo pair (raw or rectified) -> organized XYZRGB point cloud in the
// left optical frame, plus the rectified left image at the cloud's resolution, published as soon as
// the left image and its camera_info are in (the tracker's input does not wait for the right
// camera). See docs/dense_cloud.md.
#include "softtrack/dense_cloud_nodelet.h"
#include "softtrack/input_checks.h"

#include <sched.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <sstream>

#include <boost/bind/bind.hpp>
#include <cv_bridge/cv_bridge.h>
#include <opencv2/imgproc.hpp>
#include <pluginlib/class_list_macros.hpp>
#include <sensor_msgs/PointCloud2.h>
#include <sensor_msgs/image_encodings.h>
#include <sensor_msgs/point_cloud2_iterator.h>
#include <stereo_msgs/DisparityImage.h>

namespace softtrack
{

namespace
{
namespace enc = sensor_msgs::image_encodings;

/// Rectified left images held for a subscriber that reads late (the tracker node): 5 x 2.7 MB at most.
constexpr uint32_t kTrackerImageQueue = 5;

/// Colour order of a supported input encoding; false if the encoding is not supported.
bool colorOrderOf(const std::string& encoding, ColorOrder& order)
{
  if (encoding == enc::BGR8)
    order = ColorOrder::BGR;
  else if (encoding == enc::RGB8)
    order = ColorOrder::RGB;
  else if (encoding == enc::MONO8)
    order = ColorOrder::MONO;
  else
    return false;
  return true;
}

/// Grey version of an 8-bit image in `order` (no copy for mono8).
cv::Mat toGray(const cv::Mat& image, ColorOrder order)
{
  if (order == ColorOrder::MONO)
    return image;
  cv::Mat gray;
  cv::cvtColor(image, gray, order == ColorOrder::BGR ? cv::COLOR_BGR2GRAY : cv::COLOR_RGB2GRAY);
  return gray;
}

/// True if two camera_info messages describe the same calibration and image size.
bool sameCalibration(const sensor_msgs::CameraInfo& a, const sensor_msgs::CameraInfo& b)
{
  return a.width == b.width && a.height == b.height && a.D == b.D && a.K == b.K && a.R == b.R &&
         a.P == b.P && a.binning_x == b.binning_x && a.binning_y == b.binning_y &&
         a.roi.x_offset == b.roi.x_offset && a.roi.y_offset == b.roi.y_offset &&
         a.roi.width == b.roi.width && a.roi.height == b.roi.height;
}

/// Camera info of the published rectified, downsampled left image.
sensor_msgs::CameraInfoPtr workingCameraInfo(const std_msgs::Header& header, const cv::Size& size,
                                             const cv::Matx34d& projection)
{
  sensor_msgs::CameraInfoPtr info = boost::make_shared<sensor_msgs::CameraInfo>();
  info->header = header;
  info->width = size.width;
  info->height = size.height;
  info->distortion_model = "plumb_bob";
  info->D.assign(5, 0.0);
  for (int row = 0; row < 3; ++row)
    for (int col = 0; col < 3; ++col)
      info->K[3 * row + col] = projection(row, col);
  info->R = { 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0 };
  for (int row = 0; row < 3; ++row)
    for (int col = 0; col < 4; ++col)
      info->P[4 * row + col] = projection(row, col);
  return info;
}

/// An empty image message of `size` and `encoding`, and a cv::Mat header over its buffer.
sensor_msgs::ImagePtr allocateImage(const std_msgs::Header& header, const cv::Size& size,
                                    const std::string& encoding, cv::Mat& view)
{
  sensor_msgs::ImagePtr image = boost::make_shared<sensor_msgs::Image>();
  image->header = header;
  image->width = size.width;
  image->height = size.height;
  image->encoding = encoding;
  const int channels = enc::numChannels(encoding);
  image->step = size.width * channels;
  image->data.resize(static_cast<std::size_t>(image->step) * size.height);
  view = cv::Mat(size, CV_8UC(channels), image->data.data(), image->step);
  return image;
}
}  // namespace

void DenseCloudNodelet::onInit()
{
  ros::NodeHandle& nh = getNodeHandle();
  ros::NodeHandle& private_nh = getPrivateNodeHandle();

  private_nh.param("rectified", rectified_input_, false);
  private_nh.param("approximate_sync", approximate_sync_, true);
  private_nh.param("max_stamp_difference", max_stamp_difference_, 0.02);
  private_nh.param("inter_message_lower_bound", inter_message_lower_bound_, 0.02);
  private_nh.param("queue_size", queue_size_, 5);
  private_nh.param("sync_queue_size", sync_queue_size_, 10);
  private_nh.param("sync_check_period", sync_check_period_, 5.0);
  // how far matching yields to the tracker: the nice of the matching thread in this process, or,
  // with ~matching_process, of the child's scheduling group (matching_process.h)
  private_nh.param("matching_nice", matching_nice_, MatchingProcess::kDefaultGroupNice);
  if (clampNice(matching_nice_) != matching_nice_)
  {
    const int clamped = clampNice(matching_nice_);
    NODELET_ERROR("dense cloud: ~matching_nice must be 0-19 (a process may only lower its own priority), "
                  "not %d: using %d", matching_nice_, clamped);
    matching_nice_ = clamped;
  }
  private_nh.param("matching_idle", matching_idle_, true);
  // ~matching_process (default on): SGBM runs in a child process (softtrack_stereo_matcher) with a
  // session, and so a scheduling group, of its own at ~matching_nice; matching_process.h says why
  // the matching thread's own priority is not enough under roslaunch (docs/performance.md, eighth
  // and ninth rounds). Off: matching in this process, as stereo_image_proc does.
  private_nh.param("matching_process", use_matching_process_, true);
  private_nh.param("matcher_executable", matcher_executable_, defaultMatcherExecutable());
  // The matcher splits the image into ~matching_threads stripes, matched by threads that the
  // (lowered-priority) matching thread creates, so all of matching yields to the tracker. OpenCV's
  // own pool threads would not: they keep the priority of whoever started the pool, and on a
  // 2-core machine one of them running SGBM at full priority doubled the tracker's p99 latency.
  private_nh.param("matching_threads", matching_threads_, 2);
  matching_threads_ = std::max(1, matching_threads_);
  // OpenCV's thread pool is per process (the whole nodelet manager); 0 = one thread when the
  // matcher has its own threads (rectification then runs in the synchronizer's thread), else
  // OpenCV's default.
  int opencv_threads = 0;
  private_nh.param("opencv_threads", opencv_threads, 0);
  if (opencv_threads > 0)
    cv::setNumThreads(opencv_threads);
  else if (matching_threads_ > 1)
    cv::setNumThreads(1);
  queue_size_ = std::max(1, queue_size_);
  sync_queue_size_ = std::max(1, sync_queue_size_);
  sync_check_period_ = std::max(0.1, sync_check_period_);

  image_transport_ = std::make_shared<image_transport::ImageTransport>(nh);

  using boost::placeholders::_1;
  using boost::placeholders::_2;
  resetSynchronizer();
  // The inputs reach the synchronizer through onInput, which counts them (they tell which stream
  // is missing when nothing synchronizes) and resets the synchronizer when a stamp goes back.
  // Where roscpp delivers the message event, it names the publisher (the raw image transport, the
  // camera_info): seq gaps are counted per publisher. image_transport's other transports give the
  // message alone: their publishers count as one.
  using ImageEvent = ros::MessageEvent<const Image>;
  using InfoEvent = ros::MessageEvent<const CameraInfo>;
  left_raw_sub_.registerCallback(boost::function<void(const ImageEvent&)>(
      [this](const ImageEvent& event) { onInput<0>(event.getMessage(), event.getPublisherName()); }));
  right_raw_sub_.registerCallback(boost::function<void(const ImageEvent&)>(
      [this](const ImageEvent& event) { onInput<1>(event.getMessage(), event.getPublisherName()); }));
  left_image_sub_.registerCallback(boost::function<void(const sensor_msgs::ImageConstPtr&)>(
      [this](const sensor_msgs::ImageConstPtr& msg) { onInput<0>(msg, ""); }));
  right_image_sub_.registerCallback(boost::function<void(const sensor_msgs::ImageConstPtr&)>(
      [this](const sensor_msgs::ImageConstPtr& msg) { onInput<1>(msg, ""); }));
  left_info_sub_.registerCallback(boost::function<void(const InfoEvent&)>(
      [this](const InfoEvent& event) { onInput<2>(event.getMessage(), event.getPublisherName()); }));
  right_info_sub_.registerCallback(boost::function<void(const InfoEvent&)>(
      [this](const InfoEvent& event) { onInput<3>(event.getMessage(), event.getPublisherName()); }));

  reconfigure_server_ =
      std::make_shared<dynamic_reconfigure::Server<DenseCloudConfig>>(reconfigure_mutex_, private_nh);
  reconfigure_server_->setCallback(boost::bind(&DenseCloudNodelet::configCallback, this, _1, _2));

  updater_ = std::make_shared<diagnostic_updater::Updater>(nh, private_nh, getName());
  updater_->setHardwareID("stereo endoscope");
  updater_->add("dense cloud", boost::bind(&DenseCloudNodelet::diagnose, this, _1));

  // Advertise under the connect lock: a subscriber may connect before advertise() returns.
  {
    std::lock_guard<std::mutex> lock(connect_mutex_);
    ros::SubscriberStatusCallback connect_cb = boost::bind(&DenseCloudNodelet::connectCallback, this);
    image_transport::SubscriberStatusCallback image_connect_cb =
        boost::bind(&DenseCloudNodelet::connectCallback, this);
    points_pub_ = nh.advertise<sensor_msgs::PointCloud2>("points2", 1, connect_cb, connect_cb);
    // The tracker node answers every image it receives (latest-wins in its own mailbox); a queue of
    // one here lost images before it whenever its Python reader fell a frame behind.
    left_image_pub_ = image_transport_->advertise("left/image_rect_color", kTrackerImageQueue,
                                                  image_connect_cb, image_connect_cb);
    left_info_pub_ = nh.advertise<sensor_msgs::CameraInfo>("left/camera_info_rect", 1, connect_cb,
                                                           connect_cb);
    disparity_pub_ = nh.advertise<stereo_msgs::DisparityImage>("disparity", 1, connect_cb, connect_cb);
  }

  worker_ = std::thread(&DenseCloudNodelet::processingLoop, this);
  match_worker_ = std::thread(&DenseCloudNodelet::matchingLoop, this);
  sync_timer_ = nh.createWallTimer(ros::WallDuration(sync_check_period_),
                                   &DenseCloudNodelet::checkSynchronization, this);
  // force_update on a wall timer: update() waits for ros::Time, which stands still while a bag
  // is paused and jumps back when it loops (diagnostics would stop until it caught up).
  diagnostic_timer_ = nh.createWallTimer(
      ros::WallDuration(1.0), [this](const ros::WallTimerEvent&) { updater_->force_update(); });
  NODELET_INFO("dense cloud: %s input, %s synchronization",
               rectified_input_ ? "rectified" : "raw", approximate_sync_ ? "approximate" : "exact");
}

void DenseCloudNodelet::resetSynchronizer()
{
  // A new synchronizer: message_filters' policies have no reset (ApproximateTime's setReset acts on
  // the receipt time of a simulated clock only, not on stamps).
  using boost::placeholders::_1;
  using boost::placeholders::_2;
  using boost::placeholders::_3;
  using boost::placeholders::_4;
  last_input_stamps_.fill(ros::Time());
  left_sync_filter_ = std::make_shared<message_filters::Synchronizer<LeftPolicy>>(LeftPolicy(sync_queue_size_));
  left_sync_filter_->registerCallback(boost::bind(&DenseCloudNodelet::leftPairCallback, this, _1, _2));
  left_ready_.clear();
  {
    std::lock_guard<std::mutex> lock(left_mutex_);  // a new timeline: its first image is not "out of order"
    last_left_published_ = ros::Time();
  }
  if (approximate_sync_)
  {
    approximate_sync_filter_ = std::make_shared<message_filters::Synchronizer<ApproximatePolicy>>(
        ApproximatePolicy(sync_queue_size_));
    approximate_sync_filter_->registerCallback(
        boost::bind(&DenseCloudNodelet::stereoCallback, this, _1, _2, _3, _4));
    // Without a lower bound on the inter-message period, ApproximateTime holds each set until the
    // next frame arrives on every topic (one frame of latency) to be sure no better match comes.
    if (inter_message_lower_bound_ > 0.0)
      approximate_sync_filter_->setInterMessageLowerBound(ros::Duration(inter_message_lower_bound_));
  }
  else
  {
    exact_sync_filter_ =
        std::make_shared<message_filters::Synchronizer<ExactPolicy>>(ExactPolicy(sync_queue_size_));
    exact_sync_filter_->registerCallback(
        boost::bind(&DenseCloudNodelet::stereoCallback, this, _1, _2, _3, _4));
  }
}

template <int Input, class Message>
void DenseCloudNodelet::onInput(const boost::shared_ptr<const Message>& msg, const std::string& publisher)
{
  ++received_[Input];
  std::vector<std::pair<sensor_msgs::ImageConstPtr, sensor_msgs::CameraInfoConstPtr>> left_pairs;
  {
    std::lock_guard<std::mutex> lock(sync_mutex_);
    // roscpp numbers each message it publishes: a gap is messages lost before this callback (the
    // subscriber's queue under overload), which nothing else would count; per publisher, as each
    // numbers its own
    lost_before_callback_[Input] += seq_gaps_[Input].add(publisher, msg->header.seq);
    const ros::Time stamp = msg->header.stamp;
    if (stamp < last_input_stamps_[Input])
    {
      // A bag played with --loop, a restarted driver or a clock reset: both synchronizers assume
      // stamps that only grow, and would pair or hold the old messages (ExactTime keeps every
      // unfinished set newer than the last one it sent, and can fill its queue with them).
      const double back = (last_input_stamps_[Input] - stamp).toSec();
      resetSynchronizer();
      {
        std::lock_guard<std::mutex> stats(stats_mutex_);
        ++synchronizer_resets_;
      }
      std::ostringstream detail;
      detail << "dense cloud: " << kInputNames[Input] << " stamp went back by " << back
             << " s: synchronizer reset (its queued messages discarded)";
      if (shouldLog("stamp went back"))
        NODELET_WARN("%s", detail.str().c_str());
    }
    last_input_stamps_[Input] = stamp;
    if constexpr (Input == 0)
      left_sync_filter_->template add<0>(msg);
    else if constexpr (Input == 2)
      left_sync_filter_->template add<1>(msg);
    if (approximate_sync_filter_)
      approximate_sync_filter_->template add<Input>(msg);
    else
      exact_sync_filter_->template add<Input>(msg);
    left_pairs.swap(left_ready_);
  }
  // outside the lock: the other inputs' callbacks go on meanwhile
  for (const auto& pair : left_pairs)
    onLeftPair(pair.first, pair.second);
}

void DenseCloudNodelet::leftPairCallback(const sensor_msgs::ImageConstPtr& image,
                                         const sensor_msgs::CameraInfoConstPtr& info)
{
  left_ready_.emplace_back(image, info);
}

DenseCloudNodelet::LeftRect* DenseCloudNodelet::leftRect(const sensor_msgs::ImageConstPtr& image,
                                                         const sensor_msgs::CameraInfoConstPtr& info,
                                                         int factor, Refusal& refusal)
{
  for (LeftRect& entry : left_cache_)
    if (entry.factor == factor && entry.source.lock() == image)
      return &entry;
  ColorOrder order;
  if (!colorOrderOf(image->encoding, order))
  {
    refusal = { "unsupported encoding", "left '" + image->encoding + "' (supported: mono8, bgr8, rgb8)" };
    return nullptr;
  }
  if (image->width == 0 || image->height == 0)
  {
    refusal = { "image size mismatch", "left image is empty (" + std::to_string(image->width) + "x" +
                                           std::to_string(image->height) + ")" };
    return nullptr;
  }
  const std::string layout_problem = checkImageLayout(*image);
  if (!layout_problem.empty())
  {
    refusal = { "malformed image", layout_problem };
    return nullptr;
  }
  const std::string info_problem = checkCameraInfo(*info, rectified_input_, "left");
  if (!info_problem.empty())
  {
    refusal = { "invalid camera_info", info_problem };
    return nullptr;
  }
  image_geometry::PinholeCameraModel model;
  try
  {
    model.fromCameraInfo(*info);
  }
  catch (const std::exception& error)
  {
    refusal = { "invalid camera_info", error.what() };
    return nullptr;
  }
  const cv::Size full_size(image->width, image->height);
  if (model.reducedResolution() != full_size)
  {
    std::ostringstream detail;
    detail << "left image is " << full_size.width << "x" << full_size.height << " but its camera_info says "
           << model.reducedResolution().width << "x" << model.reducedResolution().height;
    refusal = { "image size mismatch", detail.str() };
    return nullptr;
  }
  const cv::Size size = downsampledSize(full_size, factor);
  if (size.width < 1 || size.height < 1)
  {
    refusal = { "image too small", "left image " + std::to_string(full_size.width) + "x" +
                                       std::to_string(full_size.height) + " at downsampling_factor " +
                                       std::to_string(factor) };
    return nullptr;
  }
  LeftRect made;
  try
  {
    cv_bridge::CvImageConstPtr cv_image = cv_bridge::toCvShare(image);  // no copy: same encoding
    std_msgs::Header header = image->header;
    header.frame_id = stripLeadingSlashes(header.frame_id);
    made.msg = allocateImage(header, size, image->encoding, made.image);
    if (rectified_input_)
    {
      downsampleImage(cv_image->image, factor, made.image);
    }
    else
    {
      if (left_maps_factor_ != factor || !sameCalibration(left_maps_info_, *info))
      {
        left_maps_ = buildRectifyMaps(model.intrinsicMatrix(), model.distortionCoeffs(), model.rotationMatrix(),
                                      model.projectionMatrix(), full_size, factor);
        left_maps_info_ = *info;
        left_maps_factor_ = factor;
      }
      rectifyImage(cv_image->image, left_maps_, made.image);
    }
  }
  catch (const cv_bridge::Exception& error)
  {
    refusal = { "unsupported encoding", error.what() };
    return nullptr;
  }
  catch (const cv::Exception& error)
  {
    refusal = { "processing error", error.what() };
    return nullptr;
  }
  made.source = image;
  made.factor = factor;
  made.projection = downsampleProjection(model.projectionMatrix(), factor);
  // a few frames: the stereo path asks for its pair's left image a frame or so after the left path
  left_cache_.push_back(std::move(made));
  while (left_cache_.size() > 4)
    left_cache_.pop_front();
  return &left_cache_.back();
}

bool DenseCloudNodelet::publishLeft(LeftRect& left, bool want_image, bool want_info)
{
  if (left.published)
    return true;
  if (left.msg->header.stamp < last_left_published_)
    return false;
  left.published = true;
  last_left_published_ = left.msg->header.stamp;
  if (want_image)
    left_image_pub_.publish(left.msg);
  if (want_info)
    left_info_pub_.publish(workingCameraInfo(left.msg->header, left.image.size(), left.projection));
  ++left_published_;
  return true;
}

void DenseCloudNodelet::onLeftPair(const sensor_msgs::ImageConstPtr& image,
                                   const sensor_msgs::CameraInfoConstPtr& info)
{
  ++left_pairs_;
  const bool want_image = left_image_pub_.getNumSubscribers() > 0;
  const bool want_info = left_info_pub_.getNumSubscribers() > 0;
  if (!want_image && !want_info)
    return;  // nobody waits for it: the stereo path rectifies it when it needs it
  int factor;
  {
    std::lock_guard<std::mutex> lock(config_mutex_);
    factor = downsampling_factor_;
  }
  Refusal refusal;
  {
    std::lock_guard<std::mutex> lock(left_mutex_);  // held while publishing: images leave in stamp order
    LeftRect* left = leftRect(image, info, factor, refusal);
    if (left != nullptr && !publishLeft(*left, want_image, want_info))
    {
      // two callback threads finished out of order: the tracker must not see time go back
      refusal = { "out of order", "left image stamped before the last one published" };
    }
  }
  if (refusal.reason.empty())
    return;
  {
    std::lock_guard<std::mutex> lock(stats_mutex_);
    ++left_refused_by_reason_[refusal.reason];
  }
  if (!shouldLog("left: " + refusal.reason))
    return;
  // "out of order" is the input outpacing the callbacks, not bad input: a warning
  if (refusal.reason == "out of order")
    NODELET_WARN("dense cloud: left image not rectified (%s): %s", refusal.reason.c_str(), refusal.detail.c_str());
  else
    NODELET_ERROR("dense cloud: left image not rectified (%s): %s", refusal.reason.c_str(), refusal.detail.c_str());
}

void DenseCloudNodelet::connectCallback()
{
  std::lock_guard<std::mutex> lock(connect_mutex_);
  const bool wanted = points_pub_.getNumSubscribers() > 0 || left_image_pub_.getNumSubscribers() > 0 ||
                      left_info_pub_.getNumSubscribers() > 0 ||
                      disparity_pub_.getNumSubscribers() > 0;
  if (!wanted && subscribed_)
  {
    left_image_sub_.unsubscribe();
    right_image_sub_.unsubscribe();
    left_raw_sub_.unsubscribe();
    right_raw_sub_.unsubscribe();
    left_info_sub_.unsubscribe();
    right_info_sub_.unsubscribe();
    subscribed_ = false;
    NODELET_DEBUG("dense cloud: no subscribers, inputs unsubscribed");
  }
  else if (wanted && !subscribed_)
  {
    ros::NodeHandle& nh = getNodeHandle();
    const image_transport::TransportHints hints("raw", ros::TransportHints(), getPrivateNodeHandle());
    if (hints.getTransport() == "raw")
    {
      left_raw_sub_.subscribe(nh, "left/image_raw", queue_size_);
      right_raw_sub_.subscribe(nh, "right/image_raw", queue_size_);
    }
    else
    {
      left_image_sub_.subscribe(*image_transport_, "left/image_raw", queue_size_, hints);
      right_image_sub_.subscribe(*image_transport_, "right/image_raw", queue_size_, hints);
    }
    left_info_sub_.subscribe(nh, "left/camera_info", queue_size_);
    right_info_sub_.subscribe(nh, "right/camera_info", queue_size_);
    subscribed_ = true;
    NODELET_DEBUG("dense cloud: subscribed to inputs");
  }
}

void DenseCloudNodelet::configCallback(DenseCloudConfig& config, uint32_t)
{
  MatcherSettings settings;
  settings.algorithm = config.stereo_algorithm == 0 ? MatcherSettings::BM : MatcherSettings::SGBM;
  settings.sgbm_mode = config.sgbm_mode;
  settings.min_disparity = config.min_disparity;
  settings.num_disparities = config.disparity_range;
  settings.block_size = config.block_size;
  settings.p1 = config.P1;
  settings.p2 = config.P2;
  settings.disp12_max_diff = config.disp12_max_diff;
  settings.prefilter_cap = config.prefilter_cap;
  settings.prefilter_size = config.prefilter_size;
  settings.texture_threshold = config.texture_threshold;
  settings.uniqueness_ratio = config.uniqueness_ratio;
  settings.speckle_window_size = config.speckle_size;
  settings.speckle_range = config.speckle_range;
  settings.threads = matching_threads_;
  settings = normalizeMatcherSettings(settings);
  // Show the values actually used (odd block size, multiple of 16, ...).
  config.disparity_range = settings.num_disparities;
  config.block_size = settings.block_size;
  config.prefilter_size = settings.prefilter_size;

  std::lock_guard<std::mutex> lock(config_mutex_);
  matcher_settings_ = settings;
  downsampling_factor_ = std::max(1, config.downsampling_factor);
  matcher_dirty_ = true;
}

void DenseCloudNodelet::drop(const std::string& reason, const std::string& detail, int pairs)
{
  {
    std::lock_guard<std::mutex> lock(stats_mutex_);
    drops_by_reason_[reason] += pairs;
    last_drop_ = reason + ": " + detail;
  }
  if (!shouldLog(reason))
    return;
  // "busy" is the newest-pair-wins policy at work when the input outpaces matching (counted in
  // diagnostics): a warning, not an error; every other reason is bad input.
  if (reason == "busy")
    NODELET_WARN("dense cloud: pair dropped (%s): %s", reason.c_str(), detail.c_str());
  else
    NODELET_ERROR("dense cloud: pair dropped (%s): %s", reason.c_str(), detail.c_str());
}

bool DenseCloudNodelet::shouldLog(const std::string& key)
{
  // NODELET_ERROR_THROTTLE throttles per call site, which would hide a second reason behind the
  // first: throttle per reason instead.
  std::lock_guard<std::mutex> lock(log_throttle_mutex_);
  const ros::WallTime now = ros::WallTime::now();
  auto it = last_logged_.find(key);
  if (it != last_logged_.end() && (now - it->second).toSec() < kErrorThrottleSeconds)
    return false;
  last_logged_[key] = now;
  return true;
}

DenseCloudNodelet::~DenseCloudNodelet()
{
  {
    std::lock_guard<std::mutex> lock(pending_mutex_);
    shutting_down_ = true;
  }
  pending_ready_.notify_all();
  {
    std::lock_guard<std::mutex> lock(match_mutex_);
  }
  match_ready_.notify_all();
  if (worker_.joinable())
    worker_.join();
  if (match_worker_.joinable())
    match_worker_.join();
}

void DenseCloudNodelet::stereoCallback(const sensor_msgs::ImageConstPtr& left_image,
                                       const sensor_msgs::ImageConstPtr& right_image,
                                       const sensor_msgs::CameraInfoConstPtr& left_info,
                                       const sensor_msgs::CameraInfoConstPtr& right_info)
{
  // Hand the set to the worker and return: the manager's callback threads never wait for matching,
  // so the subscriber queues keep both streams (a full queue would drop one side and desynchronize).
  ++synchronized_sets_;
  bool replaced = false;
  {
    std::lock_guard<std::mutex> lock(pending_mutex_);
    replaced = static_cast<bool>(pending_.left_image);
    pending_ = StereoSet{ left_image, right_image, left_info, right_info };
  }
  pending_ready_.notify_one();
  if (replaced)
    drop("busy", "a newer pair arrived before this one was processed (processing slower than input)");
}

void DenseCloudNodelet::processingLoop()
{
  while (true)
  {
    StereoSet set;
    {
      std::unique_lock<std::mutex> lock(pending_mutex_);
      pending_ready_.wait(lock, [this] { return shutting_down_ || pending_.left_image; });
      if (shutting_down_)
        return;
      std::swap(set, pending_);
    }
    processPair(set.left_image, set.right_image, set.left_info, set.right_info);
  }
}

void DenseCloudNodelet::processPair(const sensor_msgs::ImageConstPtr& left_image,
                                    const sensor_msgs::ImageConstPtr& right_image,
                                    const sensor_msgs::CameraInfoConstPtr& left_info,
                                    const sensor_msgs::CameraInfoConstPtr& right_info)
{
  const auto start = std::chrono::steady_clock::now();

  // ---- checks: every failure drops the pair with its reason -----------------------------------
  // All four stamps: ApproximateTime pairs whatever is nearest, however far apart.
  const double stamp_difference =
      stampSpread(left_image->header.stamp, right_image->header.stamp, left_info->header.stamp,
                  right_info->header.stamp);
  if (approximate_sync_ && stamp_difference > max_stamp_difference_)
  {
    std::ostringstream detail;
    detail << "stamps of the set are up to " << stamp_difference << " s apart (left image "
           << left_image->header.stamp << ", right image " << right_image->header.stamp << ", left info "
           << left_info->header.stamp << ", right info " << right_info->header.stamp
           << "; max_stamp_difference " << max_stamp_difference_ << " s)";
    drop("not synchronized", detail.str());
    return;
  }
  ColorOrder left_order, right_order;
  if (!colorOrderOf(left_image->encoding, left_order) || !colorOrderOf(right_image->encoding, right_order))
  {
    drop("unsupported encoding", "left '" + left_image->encoding + "', right '" + right_image->encoding +
                                     "' (supported: mono8, bgr8, rgb8)");
    return;
  }
  if (left_image->width != right_image->width || left_image->height != right_image->height ||
      left_image->width == 0 || left_image->height == 0)
  {
    std::ostringstream detail;
    detail << "left image " << left_image->width << "x" << left_image->height << ", right image "
           << right_image->width << "x" << right_image->height;
    drop("image size mismatch", detail.str());
    return;
  }
  for (const sensor_msgs::Image* image : { left_image.get(), right_image.get() })
  {
    const std::string layout_problem = checkImageLayout(*image);
    if (!layout_problem.empty())
    {
      drop("malformed image", layout_problem);
      return;
    }
  }
  for (const sensor_msgs::CameraInfo* info : { left_info.get(), right_info.get() })
  {
    const std::string info_problem =
        checkCameraInfo(*info, rectified_input_, info == left_info.get() ? "left" : "right");
    if (!info_problem.empty())
    {
      drop("invalid camera_info", info_problem);
      return;
    }
  }
  // StereoCameraModel asserts (aborting the whole manager) unless both cameras share a frame and
  // fx, fy, cy: check those first. The right camera's frame is irrelevant here (the cloud is in the
  // left frame) and the dVRK gives each camera its own, so the model gets the left one: accepted,
  // and said once per pair of frame ids (not an error: every dVRK stream has it).
  const std::string rectified_pair_problem = checkRectifiedPair(*left_info, *right_info);
  if (!rectified_pair_problem.empty())
  {
    drop("invalid camera_info", rectified_pair_problem);
    return;
  }
  if (left_info->header.frame_id != right_info->header.frame_id)
  {
    const std::string frame_pair = left_info->header.frame_id + "\n" + right_info->header.frame_id;
    if (noted_frame_pairs_.size() < 16 && noted_frame_pairs_.insert(frame_pair).second)  // bounded
    {
      NODELET_INFO("dense cloud: left and right camera_info have different frame ids ('%s', '%s'): "
                   "the cloud is in the left image's frame",
                   left_info->header.frame_id.c_str(), right_info->header.frame_id.c_str());
    }
  }
  image_geometry::StereoCameraModel model;
  try
  {
    sensor_msgs::CameraInfo right_in_left_frame = *right_info;  // a few hundred bytes
    right_in_left_frame.header.frame_id = left_info->header.frame_id;
    model.fromCameraInfo(*left_info, right_in_left_frame);
  }
  catch (const std::exception& error)
  {
    drop("invalid camera_info", error.what());
    return;
  }
  const cv::Size full_size(left_image->width, left_image->height);
  if (model.left().reducedResolution() != full_size || model.right().reducedResolution() != full_size)
  {
    std::ostringstream detail;
    detail << "images are " << full_size.width << "x" << full_size.height << " but camera_info says left "
           << model.left().reducedResolution().width << "x" << model.left().reducedResolution().height
           << ", right " << model.right().reducedResolution().width << "x"
           << model.right().reducedResolution().height;
    drop("image size mismatch", detail.str());
    return;
  }
  const std::string geometry_problem =
      checkStereoGeometry(geometryFromProjections(model.left().projectionMatrix(), model.right().projectionMatrix()));
  if (!geometry_problem.empty())
  {
    drop("invalid camera_info", geometry_problem);
    return;
  }

  cv_bridge::CvImageConstPtr right_cv;
  try
  {
    right_cv = cv_bridge::toCvShare(right_image);  // no copy: same encoding
  }
  catch (const cv_bridge::Exception& error)
  {
    drop("unsupported encoding", error.what());
    return;
  }

  const bool want_points = points_pub_.getNumSubscribers() > 0;
  const bool want_disparity = disparity_pub_.getNumSubscribers() > 0;

  int factor;
  MatcherSettings settings;  // the matcher itself belongs to the matching thread
  {
    std::lock_guard<std::mutex> lock(config_mutex_);
    factor = downsampling_factor_;
    settings = matcher_settings_;
  }
  const cv::Size size = downsampledSize(full_size, factor);
  if (size.width < 2 * settings.num_disparities || size.height < settings.block_size)
  {
    std::ostringstream detail;
    detail << "working image " << size.width << "x" << size.height << " is too small for "
           << settings.num_disparities << " disparities (lower downsampling_factor)";
    drop("image too small", detail.str());
    return;
  }

  std_msgs::Header header = left_image->header;
  header.frame_id = stripLeadingSlashes(header.frame_id);
  const cv::Matx34d left_projection = downsampleProjection(model.left().projectionMatrix(), factor);
  const cv::Matx34d right_projection = downsampleProjection(model.right().projectionMatrix(), factor);
  const StereoGeometry geometry = geometryFromProjections(left_projection, right_projection);

  const bool want_image = left_image_pub_.getNumSubscribers() > 0;
  const bool want_info = left_info_pub_.getNumSubscribers() > 0;
  if (want_points || want_disparity || want_image || want_info)
  {
    try
    {
      // ---- the rectified left image (the left path made and published it, normally) and the
      // rectified right one (grey), at the working resolution ------------------------------------
      LeftRect left;
      Refusal refusal;
      {
        std::lock_guard<std::mutex> lock(left_mutex_);
        LeftRect* found = leftRect(left_image, left_info, factor, refusal);
        if (found != nullptr)
        {
          // Published here when the left path has not: its camera_info is not stamped exactly as
          // the image (the set's approximate synchronization still paired them), or its callback
          // is late. Older than the last one out: the left path was first with a newer one.
          if (want_image || want_info)
            publishLeft(*found, want_image, want_info);
          left = *found;  // shares the image buffer
        }
      }
      if (!left.msg)
      {
        drop(refusal.reason, refusal.detail);
        return;
      }
      if (want_points || want_disparity)
      {
        cv::Mat right_gray_input = toGray(right_cv->image, right_order);  // 1 channel to remap
        cv::Mat right_rect(size, CV_8UC1);
        if (rectified_input_)
        {
          downsampleImage(right_gray_input, factor, right_rect);
        }
        else
        {
          if (right_maps_factor_ != factor || !sameCalibration(right_maps_info_, *right_info))
          {
            const auto& r = model.right();
            right_maps_ = buildRectifyMaps(r.intrinsicMatrix(), r.distortionCoeffs(), r.rotationMatrix(),
                                           r.projectionMatrix(), full_size, factor);
            right_maps_info_ = *right_info;
            right_maps_factor_ = factor;
          }
          rectifyImage(right_gray_input, right_maps_, right_rect);
        }

        std::unique_ptr<MatchJob> job(new MatchJob);
        job->header = header;
        job->left_rect_msg = left.msg;
        job->left_rect = left.image;
        job->right_rect = right_rect;
        job->left_order = left_order;
        job->geometry = geometry;
        job->want_points = want_points;
        job->want_disparity = want_disparity;
        job->start = start;
        bool replaced = false;
        {
          std::lock_guard<std::mutex> lock(match_mutex_);
          replaced = static_cast<bool>(match_pending_);
          match_pending_ = std::move(job);
        }
        match_ready_.notify_one();
        if (replaced)
          drop("busy", "matching is slower than the input: a newer pair replaced one not yet matched "
                       "(its rectified image was published)");
      }
    }
    catch (const cv::Exception& error)
    {
      drop("processing error", error.what());
      return;
    }
  }

  if (!(want_points || want_disparity))  // nothing to match: the pair is done here
  {
    const double ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
    std::lock_guard<std::mutex> lock(stats_mutex_);
    ++processed_pairs_;
    processing_ms_sum_ += ms;
  }
}

void DenseCloudNodelet::matchingLoop()
{
  // Matching is the biggest consumer of CPU in the pipeline, and the least urgent: the tracker
  // (which only needs the rectified image) must not queue behind it on a 2-core machine. Linux
  // lets a thread lower its own priority; ~matching_nice (default 10) sets by how much.
  if (matching_nice_ > 0 && setpriority(PRIO_PROCESS, static_cast<id_t>(syscall(SYS_gettid)), matching_nice_) != 0)
    NODELET_WARN("dense cloud: could not lower the matching thread's priority");
  // SCHED_IDLE (~matching_idle, default on): the matcher only gets CPU time that no normal thread
  // wants, so it never delays the rectified image, the tracker or the bag player, however long a
  // pair takes; a nice value alone still leaves it ~10 % of a contended core. The stripe threads it
  // creates inherit the policy.
  sched_param idle_param{};
  idle_param.sched_priority = 0;
  if (matching_idle_ && sched_setscheduler(0, SCHED_IDLE, &idle_param) != 0)
    NODELET_WARN("dense cloud: could not put the matching thread in SCHED_IDLE");
  if (use_matching_process_)
  {
    // Started here, by this thread: the child dies with the thread that started it (PDEATHSIG).
    // One that cannot start at all (not built, not executable) leaves matching in this process.
    matching_process_.reset(new MatchingProcess(matcher_executable_, matching_nice_));
    cv::Mat probe(32, 64, CV_8UC1, cv::Scalar(0)), disparity;
    MatcherSettings probe_settings;
    probe_settings.num_disparities = 16;
    const std::string error = matching_process_->compute(probe_settings, probe, probe, disparity);
    if (!error.empty())
    {
      NODELET_WARN("dense cloud: stereo matching stays in the manager's process: %s", error.c_str());
      matching_process_.reset();
      matching_fell_back_ = true;
    }
    else
    {
      NODELET_INFO("dense cloud: stereo matching in process %d (%s)", static_cast<int>(matching_process_->pid()),
                   matcher_executable_.c_str());
    }
    updateMatcherStats();
  }
  while (true)
  {
    std::unique_ptr<MatchJob> job;
    {
      std::unique_lock<std::mutex> lock(match_mutex_);
      match_ready_.wait(lock, [this] {
        std::lock_guard<std::mutex> down(pending_mutex_);
        return shutting_down_ || static_cast<bool>(match_pending_);
      });
      {
        std::lock_guard<std::mutex> down(pending_mutex_);
        if (shutting_down_)
          return;
      }
      job = std::move(match_pending_);
    }
    matchAndPublish(*job);
  }
}

void DenseCloudNodelet::matchAndPublish(MatchJob& job)
{
  const std_msgs::Header& header = job.header;
  const cv::Mat& left_rect = job.left_rect;
  const cv::Mat& right_rect = job.right_rect;
  const ColorOrder left_order = job.left_order;
  const StereoGeometry& geometry = job.geometry;
  const bool want_points = job.want_points, want_disparity = job.want_disparity;
  const cv::Size size = left_rect.size();
  double match_ms = 0.0;
  MatcherSettings settings;  // as the matcher uses them (normalized)
  {
    std::lock_guard<std::mutex> lock(config_mutex_);
    settings = normalizeMatcherSettings(matcher_settings_);
    if (!matching_process_ && (matcher_dirty_ || !matcher_))
    {
      matcher_.reset(new DisparityMatcher(matcher_settings_));
      matcher_dirty_ = false;
    }
  }
  try
  {
    // ---- matching and cloud ----------------------------------------------------------------------
    if (want_points || want_disparity)
    {
      cv::Mat disparity16;
      const auto match_start = std::chrono::steady_clock::now();
      if (matching_process_)
      {
        const std::string error = matching_process_->compute(settings, toGray(left_rect, left_order), right_rect,
                                                             disparity16);
        updateMatcherStats();
        if (!error.empty())
        {
          drop("matching failed", error);
          return;
        }
      }
      else
      {
        matcher_->compute(toGray(left_rect, left_order), right_rect, disparity16);
      }
      match_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - match_start).count();
      const int16_t invalid_below = invalidThreshold(settings);

      if (want_points)
      {
        sensor_msgs::PointCloud2Ptr cloud = boost::make_shared<sensor_msgs::PointCloud2>();
        cloud->header = header;
        cloud->height = size.height;
        cloud->width = size.width;
        cloud->is_dense = false;
        cloud->is_bigendian = false;
        sensor_msgs::PointCloud2Modifier modifier(*cloud);
        modifier.setPointCloud2FieldsByString(2, "xyz", "rgb");  // PCL PointXYZRGB layout
        modifier.resize(static_cast<std::size_t>(size.width) * size.height);
        cloud->height = size.height;  // resize() makes the cloud 1 x N; keep it organized
        cloud->width = size.width;
        cloud->row_step = cloud->point_step * size.width;
        PointLayout layout;
        layout.data = cloud->data.data();
        layout.point_step = cloud->point_step;
        layout.row_step = cloud->row_step;
        layout.xyz_offset = cloud->fields[0].offset;
        layout.rgb_offset = cloud->fields[3].offset;
        const std::size_t valid =
            disparityToCloud(disparity16, invalid_below, left_rect, left_order, geometry, layout);
        last_valid_fraction_ = static_cast<double>(valid) / (static_cast<double>(size.area()));
        points_pub_.publish(cloud);
      }
      if (want_disparity)
      {
        stereo_msgs::DisparityImagePtr disparity = boost::make_shared<stereo_msgs::DisparityImage>();
        disparity->header = header;
        sensor_msgs::Image& image = disparity->image;
        image.header = header;
        image.width = size.width;
        image.height = size.height;
        image.encoding = enc::TYPE_32FC1;
        image.step = size.width * sizeof(float);
        image.data.resize(static_cast<std::size_t>(image.step) * size.height);
        cv::Mat disparity_view(size, CV_32FC1, image.data.data(), image.step);
        disparity16.convertTo(disparity_view, CV_32F, 1.0 / 16.0);
        const float invalid = static_cast<float>(settings.min_disparity - 1);
        disparity_view.setTo(invalid, disparity16 < invalid_below);
        disparity->f = static_cast<float>(geometry.fx);
        disparity->T = static_cast<float>(geometry.baseline);
        disparity->min_disparity = static_cast<float>(settings.min_disparity);
        disparity->max_disparity = static_cast<float>(settings.min_disparity + settings.num_disparities - 1);
        disparity->delta_d = 1.0f / 16.0f;
        disparity->valid_window.width = size.width;
        disparity->valid_window.height = size.height;
        disparity_pub_.publish(disparity);
      }
    }
  }
  catch (const cv::Exception& error)
  {
    drop("processing error", error.what());
    return;
  }
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - job.start).count();
  std::lock_guard<std::mutex> lock(stats_mutex_);
  ++processed_pairs_;
  processing_ms_sum_ += ms;
  matching_ms_sum_ += match_ms;
}

void DenseCloudNodelet::checkSynchronization(const ros::WallTimerEvent&)
{
  const uint64_t left = received_[0], right = received_[1], left_info = received_[2],
                 right_info = received_[3], sets = synchronized_sets_;
  const uint64_t new_left = left - last_left_images_, new_right = right - last_right_images_;
  const uint64_t new_left_info = left_info - last_left_infos_, new_right_info = right_info - last_right_infos_;
  const uint64_t new_sets = sets - last_synchronized_sets_;
  const uint64_t left_pairs = left_pairs_, new_left_pairs = left_pairs - last_left_pairs_;
  last_left_pairs_ = left_pairs;
  last_left_images_ = left;
  last_right_images_ = right;
  last_left_infos_ = left_info;
  last_right_infos_ = right_info;
  last_synchronized_sets_ = sets;
  if (new_left > 0 && new_left_info > 0 && new_left_pairs == 0 && shouldLog("left never paired"))
    NODELET_WARN("dense cloud: no left image had a camera_info of its own stamp in the last %.1f s (received "
                 "%lu left images, %lu left camera_info): the rectified left image waits for the stereo "
                 "pair, i.e. for the right camera",
                 sync_check_period_, static_cast<unsigned long>(new_left), static_cast<unsigned long>(new_left_info));
  const uint64_t arrived = std::max(new_left, new_right);
  if (arrived > 0 && new_sets == 0)
  {
    std::ostringstream detail;
    detail << "no synchronized set in the last " << sync_check_period_ << " s; received left/image_raw "
           << new_left << ", right/image_raw " << new_right << ", left/camera_info " << new_left_info
           << ", right/camera_info " << new_right_info << " ("
           << (approximate_sync_ ? "approximate" : "exact")
           << " sync; check topic names and that all four stamps match)";
    drop("inputs never synchronized", detail.str(), static_cast<int>(arrived));
  }
}

void DenseCloudNodelet::diagnose(diagnostic_updater::DiagnosticStatusWrapper& status)
{
  std::lock_guard<std::mutex> lock(stats_mutex_);
  uint64_t dropped = 0;
  for (const auto& entry : drops_by_reason_)
    dropped += entry.second;
  if (dropped == 0)
    status.summary(diagnostic_msgs::DiagnosticStatus::OK,
                   subscribed_ ? "processing" : "idle (no subscribers)");
  else
    status.summary(diagnostic_msgs::DiagnosticStatus::WARN, "pairs dropped; last: " + last_drop_);
  status.add("processed pairs", processed_pairs_);
  status.add("dropped pairs", dropped);
  for (const auto& entry : drops_by_reason_)
    status.add("dropped: " + entry.first, entry.second);
  status.add("mean processing ms", processed_pairs_ ? processing_ms_sum_ / processed_pairs_ : 0.0);
  status.add("mean matching ms", processed_pairs_ ? matching_ms_sum_ / processed_pairs_ : 0.0);
  status.add("valid point fraction (last cloud)", last_valid_fraction_);
  status.add("received left images", static_cast<uint64_t>(received_[0]));
  status.add("received right images", static_cast<uint64_t>(received_[1]));
  status.add("received left camera_info", static_cast<uint64_t>(received_[2]));
  status.add("received right camera_info", static_cast<uint64_t>(received_[3]));
  status.add("lost before the callback: left images", static_cast<uint64_t>(lost_before_callback_[0]));
  status.add("lost before the callback: right images", static_cast<uint64_t>(lost_before_callback_[1]));
  // images the synchronizer discarded without a partner (or still holds): received - sets
  status.add("left images never paired", static_cast<uint64_t>(received_[0]) - synchronized_sets_);
  status.add("synchronizer resets (stamps went back)", synchronizer_resets_);
  status.add("synchronized sets", static_cast<uint64_t>(synchronized_sets_));
  // the rectified left image's own path (left image + its camera_info, no right image needed)
  status.add("left pairs", static_cast<uint64_t>(left_pairs_));
  status.add("rectified left images", static_cast<uint64_t>(left_published_));
  uint64_t left_refused = 0;
  for (const auto& entry : left_refused_by_reason_)
  {
    left_refused += entry.second;
    status.add("left image refused: " + entry.first, entry.second);
  }
  status.add("left images refused", left_refused);
  status.add("subscribed", subscribed_ ? "yes" : "no");
  const int matcher_pid = matcher_pid_;
  // the child's PID; 0 between a dead child and the next pair, which starts another
  status.add("matching process", !use_matching_process_ ? std::string("off") :
                                 matching_fell_back_ ? std::string("none (matching in the manager)") :
                                                       std::to_string(matcher_pid));
  status.add("matching process starts", static_cast<uint64_t>(matcher_starts_));
}

void DenseCloudNodelet::updateMatcherStats()
{
  matcher_pid_ = matching_process_ ? static_cast<int>(matching_process_->pid()) : 0;
  matcher_starts_ = matching_process_ ? matching_process_->starts() : 0;
}

}  // namespace softtrack

PLUGINLIB_EXPORT_CLASS(softtrack::DenseCloudNodelet, nodelet::Nodelet)
