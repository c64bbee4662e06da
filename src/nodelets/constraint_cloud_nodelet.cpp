// softtrack/ConstraintCloudNodelet: the dense cloud's points inside the tracked active constraint.
//
// Subscribes `points2` (organized cloud, e.g. DenseCloudNodelet's) and `constraint`
// (softtrack/ActiveConstraint, computed on the image whose pixels are the cloud's rows and
// columns). Both carry the left image's stamp; whichever of a pair arrives second triggers the
// selection. Publishes `constraint_points` (PointCloud2, the cloud's frame and the constraint's
// stamp; empty when the constraint is not valid, so that no stale points stand for a lost AC) and
// `constraint_marker` (the AC boundary on the surface, a green line strip). Lazy: subscribes only
// while someone listens. Running in the dense cloud's nodelet manager, clouds are passed by pointer.
//
// Bad input never stops the nodelet: a malformed cloud is dropped (not cached); a valid constraint
// that cannot select points (fewer than 3 vertices, a non-finite vertex, a zero image size or one
// that is not the cloud's) is counted as dropped and answered with an empty constraint_points, as
// a not valid one. A stamp more than a second older than the newest of its topic (a bag played
// with --loop, a restarted camera) empties both caches. Diagnostics count each reason.
#include <chrono>
#include <deque>
#include <map>
#include <mutex>
#include <sstream>
#include <stdexcept>

#include <boost/bind/bind.hpp>
#include <diagnostic_updater/diagnostic_updater.h>
#include <nodelet/nodelet.h>
#include <pluginlib/class_list_macros.hpp>
#include <ros/ros.h>
#include <sensor_msgs/PointCloud2.h>
#include <visualization_msgs/Marker.h>

#include "softtrack/ActiveConstraint.h"
#include "softtrack/polygon_select.h"

namespace softtrack
{

class ConstraintCloudNodelet : public nodelet::Nodelet
{
private:
  void onInit() override
  {
    ros::NodeHandle& nh = getNodeHandle();
    ros::NodeHandle& pnh = getPrivateNodeHandle();
    pnh.param("cache_size", cache_size_, 10);
    pnh.param("marker_width", marker_width_, 0.0015);
    auto connect = boost::bind(&ConstraintCloudNodelet::connectCallback, this);
    std::lock_guard<std::mutex> lock(connect_mutex_);
    points_pub_ = nh.advertise<sensor_msgs::PointCloud2>("constraint_points", 2, connect, connect);
    marker_pub_ = nh.advertise<visualization_msgs::Marker>("constraint_marker", 2, connect, connect);
    updater_.reset(new diagnostic_updater::Updater(nh, pnh, getName()));
    updater_->setHardwareID("softtrack");
    updater_->add("constraint cloud", this, &ConstraintCloudNodelet::diagnose);
    // force_update on a wall timer: update() waits for ros::Time, which stands still while a bag
    // is paused and jumps back when it loops (diagnostics would stop until it caught up).
    diag_timer_ = nh.createWallTimer(ros::WallDuration(1.0),
                                     [this](const ros::WallTimerEvent&) { updater_->force_update(); });
  }

  void connectCallback()
  {
    std::lock_guard<std::mutex> lock(connect_mutex_);
    const bool wanted = points_pub_.getNumSubscribers() > 0 || marker_pub_.getNumSubscribers() > 0;
    ros::NodeHandle& nh = getNodeHandle();
    if (wanted && !cloud_sub_)
    {
      cloud_sub_ = nh.subscribe("points2", 2, &ConstraintCloudNodelet::cloudCallback, this,
                                ros::TransportHints().tcpNoDelay());
      constraint_sub_ = nh.subscribe("constraint", 10, &ConstraintCloudNodelet::constraintCallback,
                                     this, ros::TransportHints().tcpNoDelay());
    }
    else if (!wanted && cloud_sub_)
    {
      cloud_sub_.shutdown();
      constraint_sub_.shutdown();
    }
  }

  void cloudCallback(const sensor_msgs::PointCloud2ConstPtr& cloud)
  {
    const std::string problem = checkOrganizedCloud(*cloud);
    if (!problem.empty())
    {
      drop("malformed cloud", problem);
      return;
    }
    ActiveConstraintConstPtr match;
    {
      std::lock_guard<std::mutex> lock(cache_mutex_);
      resetIfStampWentBack(last_cloud_stamp_, cloud->header.stamp, "points2");
      match = takeMatching(constraints_, cloud->header.stamp);
      if (!match)
        push(clouds_, cloud);
    }
    if (match)
      select(cloud, match);
  }

  void constraintCallback(const ActiveConstraintConstPtr& constraint)
  {
    sensor_msgs::PointCloud2ConstPtr match;
    {
      std::lock_guard<std::mutex> lock(cache_mutex_);
      resetIfStampWentBack(last_constraint_stamp_, constraint->header.stamp, "constraint");
      match = takeMatching(clouds_, constraint->header.stamp);
      if (!match)
        push(constraints_, constraint);
    }
    if (match)
      select(match, constraint);
  }

  /// Caches hold messages of newer stamps than any to come after a jump back, and would never match
  /// again (until pushed out): empty them when a stamp is more than kJumpBackSeconds older than
  /// the newest of its topic. Smaller steps back are normal on `constraint` (the tracker's watchdog
  /// stamps its "lost" messages with the current time, frames carry their capture time) and need
  /// nothing: the caches match by stamp. The caller holds cache_mutex_.
  void resetIfStampWentBack(ros::Time& newest, const ros::Time& stamp, const char* topic)
  {
    if (!newest.isZero() && (newest - stamp).toSec() > kJumpBackSeconds)
    {
      const double back = (newest - stamp).toSec();  // before `newest` (one of the two) is cleared
      clouds_.clear();
      constraints_.clear();
      last_cloud_stamp_ = last_constraint_stamp_ = ros::Time();
      {
        std::lock_guard<std::mutex> lock(stats_mutex_);
        ++cache_resets_;
      }
      if (shouldLog("stamp went back"))
        NODELET_WARN("constraint cloud: %s stamp went back by %.3f s: caches emptied", topic, back);
    }
    if (stamp > newest)
      newest = stamp;
  }

  void drop(const std::string& reason, const std::string& detail)
  {
    {
      std::lock_guard<std::mutex> lock(stats_mutex_);
      ++dropped_;
      ++drops_by_reason_[reason];
      last_error_ = reason + ": " + detail;
    }
    if (shouldLog(reason))  // throttled per reason, not per call site
      NODELET_ERROR("constraint cloud: skipped (%s): %s", reason.c_str(), detail.c_str());
  }

  bool shouldLog(const std::string& key)
  {
    std::lock_guard<std::mutex> lock(log_mutex_);
    const ros::WallTime now = ros::WallTime::now();
    auto it = last_logged_.find(key);
    if (it != last_logged_.end() && (now - it->second).toSec() < 5.0)
      return false;
    last_logged_[key] = now;
    return true;
  }

  template <class Ptr>
  void push(std::deque<Ptr>& cache, const Ptr& item)
  {
    cache.push_back(item);
    while (static_cast<int>(cache.size()) > cache_size_)
      cache.pop_front();
  }

  template <class Ptr>
  Ptr takeMatching(std::deque<Ptr>& cache, const ros::Time& stamp)
  {
    for (auto it = cache.begin(); it != cache.end(); ++it)
      if ((*it)->header.stamp == stamp)
      {
        Ptr found = *it;
        cache.erase(cache.begin(), it + 1);  // older ones can no longer be matched
        return found;
      }
    return Ptr();
  }

  void select(const sensor_msgs::PointCloud2ConstPtr& cloud, const ActiveConstraintConstPtr& ac)
  {
    const auto t0 = std::chrono::steady_clock::now();
    sensor_msgs::PointCloud2 out;
    std::vector<cv::Point2f> polygon;
    try
    {
      std::string problem;
      if (ac->valid)
      {
        for (const auto& p : ac->polygon)
          polygon.emplace_back(p.x, p.y);
        problem = checkConstraintSize(ac->image_width, ac->image_height, cloud->width, cloud->height);
        if (!problem.empty())
          drop("constraint size mismatch", problem);
        else
        {
          problem = checkConstraintPolygon(polygon, ac->image_width, ac->image_height);
          if (!problem.empty())
            drop("invalid polygon", problem);
        }
      }
      if (ac->valid && problem.empty())
      {
        polygon = scalePolygon(polygon, ac->image_width, ac->image_height, cloud->width, cloud->height);
        out = selectInsidePolygon(*cloud, polygon);
      }
      else  // no constraint known for this image: no points (never stale ones)
      {
        polygon.clear();
        out.header = cloud->header;
        out.fields = cloud->fields;
        out.point_step = cloud->point_step;
        out.height = 1;
        out.width = 0;
        out.is_dense = true;
      }
    }
    catch (const std::invalid_argument& e)
    {
      drop("malformed cloud", e.what());
      return;
    }
    out.header.stamp = ac->header.stamp;
    out.header.frame_id = cloud->header.frame_id;
    points_pub_.publish(out);
    const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();

    if (marker_pub_.getNumSubscribers() > 0)
    {
      visualization_msgs::Marker m;
      m.header = out.header;
      m.ns = "softtrack_constraint";
      m.id = 0;
      m.type = visualization_msgs::Marker::LINE_STRIP;
      m.pose.orientation.w = 1.0;
      m.scale.x = marker_width_;
      m.color.g = 1.0;
      m.color.a = 1.0;
      m.lifetime = ros::Duration(0.5);
      if (!polygon.empty())
      {
        m.action = visualization_msgs::Marker::ADD;
        m.points = polygonOnSurface(*cloud, polygon);
        if (!m.points.empty())
          m.points.push_back(m.points.front());
      }
      if (m.points.size() < 2)
        m.action = visualization_msgs::Marker::DELETE;
      marker_pub_.publish(m);
    }
    std::lock_guard<std::mutex> lock(stats_mutex_);
    ++published_;
    ms_sum_ += ms;
    ms_max_ = std::max(ms_max_, ms);
    last_points_ = out.width;
  }

  void diagnose(diagnostic_updater::DiagnosticStatusWrapper& st)
  {
    std::lock_guard<std::mutex> lock(stats_mutex_);
    if (dropped_ > 0)
      st.summary(diagnostic_msgs::DiagnosticStatus::WARN, "dropped; last: " + last_error_);
    else
      st.summary(diagnostic_msgs::DiagnosticStatus::OK, "ok");
    st.add("published", published_);
    st.add("dropped", dropped_);
    for (const auto& entry : drops_by_reason_)
      st.add("dropped: " + entry.first, entry.second);
    st.add("cache resets (stamps went back)", cache_resets_);
    st.add("mean ms", published_ ? ms_sum_ / published_ : 0.0);
    st.add("max ms", ms_max_);
    st.add("last points", last_points_);
  }

  static constexpr double kJumpBackSeconds = 1.0;
  int cache_size_ = 10;
  double marker_width_ = 0.0015;
  std::mutex connect_mutex_, cache_mutex_, stats_mutex_, log_mutex_;
  ros::Subscriber cloud_sub_, constraint_sub_;
  ros::Publisher points_pub_, marker_pub_;
  std::deque<sensor_msgs::PointCloud2ConstPtr> clouds_;
  std::deque<ActiveConstraintConstPtr> constraints_;
  ros::Time last_cloud_stamp_, last_constraint_stamp_;
  std::map<std::string, ros::WallTime> last_logged_;
  std::shared_ptr<diagnostic_updater::Updater> updater_;
  ros::WallTimer diag_timer_;
  uint64_t published_ = 0, dropped_ = 0, cache_resets_ = 0;
  std::map<std::string, uint64_t> drops_by_reason_;
  double ms_sum_ = 0.0, ms_max_ = 0.0;
  uint32_t last_points_ = 0;
  std::string last_error_;
};

}  // namespace softtrack

PLUGINLIB_EXPORT_CLASS(softtrack::ConstraintCloudNodelet, nodelet::Nodelet)
