# Passed as -DCMAKE_PROJECT_INCLUDE=... by scripts/build_interfaces.sh.
#
# The PyPI ROS wheels export CMake targets (e.g. geometry_msgs::..._rosidl_generator_py) whose
# INTERFACE_INCLUDE_DIRECTORIES name directories of the machine the wheels were built on
# (/opt/python/cp311-cp311/include/...). CMake refuses imported targets with non-existent
# include paths at generate time, so at the end of configuration drop those entries from every
# imported target. Entries that exist, and generator expressions, are kept as they are.
cmake_minimum_required(VERSION 3.21)  # DIRECTORY property IMPORTED_TARGETS

function(_gpv_prune_missing_include_dirs_in dir)
  get_property(_targets DIRECTORY "${dir}" PROPERTY IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_kept "")
    set(_dropped "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "\\$<" OR EXISTS "${_dir}")
        list(APPEND _kept "${_dir}")
      else()
        list(APPEND _dropped "${_dir}")
      endif()
    endforeach()
    if(_dropped)
      message(STATUS "gpv_pose: dropped missing include dirs of ${_target}: ${_dropped}")
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
  get_property(_subdirs DIRECTORY "${dir}" PROPERTY SUBDIRECTORIES)
  foreach(_subdir IN LISTS _subdirs)
    _gpv_prune_missing_include_dirs_in("${_subdir}")
  endforeach()
endfunction()

function(_gpv_prune_missing_include_dirs)
  _gpv_prune_missing_include_dirs_in("${CMAKE_SOURCE_DIR}")
endfunction()

# Run after the whole CMakeLists.txt (all find_package calls) has been read.
cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL _gpv_prune_missing_include_dirs)
